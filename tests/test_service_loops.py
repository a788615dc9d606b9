"""The service's per-vehicle loops made fleet-wide masks (issue 12) do exactly what the
loops did: the references below are the implementations they replaced, kept verbatim
(:meth:`FormationService._send_refs`'s engage check per vehicle, :meth:`_engage`, the
status snapshot built vehicle by vehicle, :meth:`TickPacer.sample_many` sample by sample
while buffering). Old and new are driven on the same inputs, side by side, and must send
the same setpoints, start the same engage tasks in the same order, end in the same
state and report the same status, on hostile fleets: vehicles that never connect (no
home, no samples), NaN homes, mixed PX4/ArduPilot fleets, engage refusals and slow ACKs,
failsafes (vehicles leaving OFFBOARD), an operator's HOLD, the takeover in between."""

from __future__ import annotations

import asyncio
import dataclasses
import heapq
import math
import types

import numpy as np
import pytest

from gcs.core.tracks import TrackStore
from gcs.mission.synthetic import synthetic
from gcs.service import service as service_mod
from gcs.service.link import VehicleLink
from gcs.service.pacing import TickPacer
from gcs.service.plausibility import REJECT_KINDS, GateBounds
from gcs.service.recorder import Recorder
from gcs.service.rxtable import LinkTable
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.status import EVENTS_KEPT, EdgeDelay, ServiceStatus, VehicleHealth
from protocol.clock import SimClock

pytestmark = pytest.mark.timeout(120)

DT = 0.02


# --- the previous implementation, verbatim (gcs.service.service before issue 12's masks) --
def old_send_refs(self, t, refs, alive, engage=True):
    """FormationService._send_refs."""
    opt = self.opt
    home_up = self.fleet.home_up()
    send = alive & np.isfinite(home_up)
    refs, ok = self.tick.guarded(t, refs, home_up, send)
    send &= ok
    idx = np.nonzero(send)[0]
    climb_rate, vertical = self.tick.wire(refs, idx, home_up)
    climb_up = self.tick.form.climb_rates(refs[idx], self.tick.at[idx])
    self.fleet.send_setpoints(
        t + self.pacer.stamp_lead, refs, idx, home_up, vertical, climb_rate, climb_up
    )
    if not engage:
        return
    offboard = self.fleet.offboard_mask()
    mine = np.zeros(self.n, dtype=bool)
    mine[idx] = True
    heard = self.fleet.heartbeat_times()
    keep = self.engaged.copy()
    lost = self.tick.note_modes(t, np.where(mine, offboard, keep), np.where(mine, heard, -np.inf))
    if self.t0 is not None and not self.held:
        self.rec.offboard_losses += lost
    if self.held or not (opt.reengage or self.t0 is None):
        return
    for i in idx[~self.engaged[idx]].tolist():
        busy = i in self._engaging and not self._engaging[i].done()
        if not busy:
            assert self._tg is not None
            self._engaging[i] = self._tg.create_task(self._engage(i), name=f"engage-{i}")


async def old_engage(self, i):
    """FormationService._engage."""
    if await self.fleet.engage(i) and not self.held:
        self.tick.engage_accepted(i, self.clock.now())


def old_vehicles(self):
    """The vehicles and edges of FormationService.status."""
    now = self.clock.now()
    sc = self.scenario
    ctl = self.ctl
    tau = self.mission_time()
    alive = self.health.peek(now)
    times = self.tracks.latest_time
    states = self.tracks.latest_state()
    links = self.links
    vehicles = []
    for i, vid in enumerate(sc.vehicle_ids):
        heard = bool(math.isfinite(times[i]))
        x = states[i]
        lk = links[i] if i < len(links) else None
        vehicles.append(
            VehicleHealth(
                sysid=vid,
                alive=bool(alive[i]),
                sample_time_s=float(times[i]),
                position_m=tuple(float(v) for v in x[:3]) if heard else None,
                velocity_mps=tuple(float(v) for v in x[3:]) if heard else None,
                link_age_s=float(now - times[i]),
                loss_fraction=0.0 if lk is None else lk.lost / max(1, lk.unique_frames + lk.lost),
                rejected=0 if lk is None else sum(lk.rejected.values()),
                reboots=0 if lk is None else len(lk.reboot_times),
                mode=None if lk is None or lk.status.mode is None else lk.status.mode.name,
            )
        )
    edges = []
    if ctl is not None and tau is not None:
        e = ctl.edges
        ages = ctl.row_ages(tau)
        w = ctl.links(tau).weights[:, 0]
        for r in np.nonzero((w > 0) & ~e.is_self)[0]:
            src, dst = int(e.src[r]), int(e.dst[r])
            edges.append(EdgeDelay(sc.vehicle_ids[src], sc.vehicle_ids[dst], float(ages[r])))
    return tuple(vehicles), tuple(edges)


def old_rejected_totals(fleet):
    """FleetLinks.rejected_totals."""
    out: dict[str, int] = {}
    for lk in fleet.links:
        for kind, c in lk.rejected.items():
            out[kind] = out.get(kind, 0) + c
    return out


class OldPacer(TickPacer):
    """TickPacer's jitter buffer before issue 12: a heap of (t, seq, i, state), sample by
    sample."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._heap: list = []

    def sample(self, i, t, state):
        self._newest_sample = max(self._newest_sample, t)
        self._arrived[i] = max(self._arrived[i], t)
        self._sample_event.set()
        self._gave_up[i] = False
        if self.buffering:
            self._held_seq += 1
            heapq.heappush(self._heap, (t, self._held_seq, i, state))
        else:
            self.ingest(i, t, state)

    def sample_many(self, rows, t, states):
        if not rows.size:
            return
        if self.buffering:
            for k in range(rows.size):
                self.sample(int(rows[k]), float(t[k]), states[k])
            return
        self._newest_sample = max(self._newest_sample, float(t.max()))
        self._arrived[rows] = np.maximum(self._arrived[rows], t)
        self._sample_event.set()
        self._gave_up[rows] = False
        assert self.ingest_many is not None
        self.ingest_many(rows, t, states)

    def release(self, upto):
        held = self._heap
        while held and held[0][0] <= upto + 1e-9:
            t, _, i, state = heapq.heappop(held)
            self.ingest(i, t, state)


def _scenario(n: int, seed: int):
    """A synthetic ring fleet, 250 vehicles per link (MAVLink system ids are 1..255 per
    link), as ``benchmarks/bench_service.py`` flies it."""
    sc = synthetic(n, seed=seed)
    sysids = tuple(k % 250 + 1 for k in range(n))
    urls = tuple(f"udpin://127.0.0.1:{14540 + k // 250}" for k in range(n))
    return dataclasses.replace(sc, vehicle_sysids=sysids, vehicle_links=urls)


# --- a scripted fleet: the same answers to both services -----------------------------------
class ScriptedFleet:
    """What _send_refs asks of FleetLinks, scripted: homes (NaN where unknown), the modes
    and times of the HEARTBEATs, engage answers that depend only on (vehicle, attempt)."""

    def __init__(self, n: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.n = n
        self.seed = seed
        self.home = rng.uniform(-3, 3, n)
        self.home[rng.random(n) < 0.15] = np.nan  # no home yet (never connects)
        self.px4 = rng.random(n) < 0.6  # the rest ArduPilot (no offboard-loss failsafe)
        self.offboard = np.zeros(n, dtype=bool)
        self.hb = np.full(n, -np.inf)
        self.attempts = np.zeros(n, dtype=np.int64)
        self.sent: list[tuple] = []
        self.engages: list[tuple[int, int]] = []

    def home_up(self):
        return self.home.copy()

    def offboard_mask(self):
        return self.offboard.copy()

    def heartbeat_times(self):
        return self.hb.copy()

    def offboard_loss_applies(self):
        return self.px4.copy()

    def send_setpoints(self, stamp, refs, idx, home_up, vertical, climb_rate, climb_up):
        self.sent.append(
            (stamp, refs.copy(), idx.copy(), home_up.copy(), dict(vertical), climb_rate, climb_up)
        )

    async def engage(self, i: int) -> bool:
        a = int(self.attempts[i])
        self.attempts[i] += 1
        self.engages.append((i, a))
        h = (i * 7919 + a * 104729 + self.seed) % 97
        for _ in range(h % 5):  # a slow ACK: some loop iterations
            await asyncio.sleep(0)
        return h % 3 != 0  # a third refused


def _service(n: int, seed: int, old: bool) -> tuple[FormationService, ScriptedFleet]:
    sc = _scenario(n, seed)
    svc = FormationService(sc, ServiceOptions(link_timeout=0.5), SimClock(sc.dt))
    fleet = ScriptedFleet(n, seed)
    svc.fleet = fleet
    if old:
        svc._send_refs = types.MethodType(old_send_refs, svc)
        svc._engage = types.MethodType(old_engage, svc)
    return svc, fleet


async def _drive(svc: FormationService, fleet: ScriptedFleet, seed: int, ticks: int) -> list:
    """Engaging, takeover, failsafes, an operator HOLD: the ticks' course-keeping
    references out through _send_refs, every input scripted from ``seed``."""
    rng = np.random.default_rng(seed + 1)
    n = svc.n
    sc = svc.scenario
    silent = rng.random(n) < 0.1  # never send a sample
    state = np.asarray(sc.initial_state, dtype=float).copy()
    trace = []
    async with asyncio.TaskGroup() as tg:
        svc._tg = tg
        for k in range(ticks):
            t = svc.clock.now()
            rows = np.flatnonzero(~silent & (rng.random(n) < 0.9))
            svc.tracks.add_many(rows, np.full(rows.size, t), state[rows])
            for i in rows.tolist():
                svc.health.arrived(i, t)
            state[:, :3] += state[:, 3:] * sc.dt
            # the vehicles that accepted report OFFBOARD a little later; some fail safe
            fresh = svc.engaged & (rng.random(n) < 0.5)
            fleet.offboard[fresh] = True
            fleet.hb[fresh] = t
            if k > 10:
                drop = fleet.offboard & (rng.random(n) < 0.03)
                fleet.offboard[drop] = False
                fleet.hb[drop] = t
            if k == 25:
                svc.tick.take_over(t, 0.0)
            svc.held = 40 <= k < 46
            if k == 50:
                fleet.home[rng.random(n) < 0.1] = np.nan  # homes lost
            alive = svc.health.update(t)
            svc.tick.offboard_timeouts(t, fleet.offboard_loss_applies())
            refs = svc.tick.hold(t)
            svc._send_refs(t, refs, alive if k % 2 else np.ones(n, dtype=bool))
            trace.append(
                (
                    svc.engaged.copy(),
                    svc.rec.offboard_losses,
                    sorted(i for i, tk in svc._engaging.items() if not tk.done()),
                )
            )
            for _ in range(3):
                await asyncio.sleep(0)
            svc.clock.advance(1)
        for tk in svc._engaging.values():
            tk.cancel()
    return trace


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and _same(tuple(vars(a).values()), tuple(vars(b).values()))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize(("n", "seed"), [(2, 3), (7, 0), (60, 1), (200, 2)])
def test_the_engage_mask_sends_and_engages_what_the_check_per_vehicle_did(n, seed):
    runs = []
    for old in (True, False):
        svc, fleet = _service(n, seed, old)
        trace = asyncio.run(_drive(svc, fleet, seed, ticks=70))
        runs.append((svc, fleet, trace))
    (so, fo, to), (sn, fn, tn) = runs
    assert fo.engages, "the script engages vehicles"
    assert any(a > 0 for _, a in fo.engages), "and some again (refusals, failsafes)"
    assert so.rec.offboard_losses > 0 or n <= 2
    assert fn.engages == fo.engages  # the same tasks in the same order
    assert _same(fn.sent, fo.sent)  # the same setpoints
    assert _same(tn, to)  # the same engaged vehicles, losses and busy tasks every tick
    assert [t.get_name() for t in sn._engaging.values()] == [
        t.get_name() for t in so._engaging.values()
    ]


def _linked_service(n: int, seed: int) -> FormationService:
    """A service with its links and table (no sockets) in a hostile state: vehicles never
    heard, NaN states, losses, refusals, reboots, modes."""
    from gcs.service.link import Px4Mode

    sc = _scenario(n, seed)
    clock = SimClock(sc.dt)
    svc = FormationService(sc, ServiceOptions(), clock)
    rng = np.random.default_rng(seed)
    bounds = GateBounds.from_limits(sc.limits)
    table = LinkTable([bounds] * n)
    links = [
        VehicleLink(k, sc.sysids[k], None, None, None, clock, None, None, None, table=table, row=k)
        for k in range(n)
    ]
    svc.fleet.table = table
    svc.fleet.links = links
    sq = table.seq
    sq.has[:] = rng.random(n) < 0.8
    sq.first[:] = rng.integers(0, 50, n)
    sq.newest[:] = sq.first + rng.integers(0, 500, n)
    sq.unique[:] = np.minimum(sq.newest - sq.first + 1, rng.integers(0, 600, n))
    table.gate.counts[:, 1:] = rng.integers(0, 3, (n, len(REJECT_KINDS))) * (
        rng.random((n, len(REJECT_KINDS))) < 0.3
    )
    modes = list(Px4Mode)
    for k, lk in enumerate(links):
        lk.reboot_times.extend([1.0] * int(rng.integers(0, 3)))
        if rng.random() < 0.7:
            lk.status.mode = modes[k % len(modes)]
    state = np.asarray(sc.initial_state, dtype=float).copy()
    state[rng.random(n) < 0.1, 2] = np.nan
    state[-1, 3] = np.nan
    heard = rng.random(n) < 0.85
    heard[0] = False  # never heard
    for i in np.flatnonzero(heard).tolist():
        svc.tracks.add(i, 0.0, state[i])
        svc.health.arrived(i, 0.0)
    clock.advance(7)
    return svc


@pytest.mark.parametrize(("n", "seed"), [(2, 0), (9, 1), (120, 2), (600, 3)])
def test_the_status_from_the_fleet_arrays_is_the_status_vehicle_by_vehicle(n, seed):
    svc = _linked_service(n, seed)
    for flying in (False, True):
        if flying:
            svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
        st = svc.status()
        vehicles, edges = old_vehicles(svc)
        assert _same(list(st.vehicles), list(vehicles))  # field by field, types included
        assert list(st.edges) == list(edges)
        assert all(type(e.src) is type(x.src) for e, x in zip(st.edges, edges, strict=True))
        assert not st.vehicles[0].heard and math.isnan(st.vehicles[-1].velocity_mps[0])
        assert st.telemetry_rejected == tuple(old_rejected_totals(svc.fleet).items())
        assert svc.rejected_totals() == old_rejected_totals(svc.fleet)
    # before the links exist (connecting): the same defaults
    bare = FormationService(_scenario(n, seed), ServiceOptions(), SimClock(DT))
    vehicles, _ = old_vehicles(bare)
    assert list(bare.status().vehicles) == list(vehicles)


def _pacers(n: int, ingest_many: bool):
    """An old and a new lockstep pacer with a jitter buffer, each feeding its own tracks
    and recorder through the service's ingest functions (offset 0: lockstep's shared
    clock), and logging what they ingest."""
    sc = synthetic(n, seed=0)
    out = []
    for cls in (OldPacer, TickPacer):
        tracks = TrackStore(n)
        rec = Recorder(sc.limits, DT, n, 0.1)
        log: list = []
        runs: list = []

        def one(i, t, state, tracks=tracks, rec=rec, log=log):
            tracks.add(i, t, state)
            rec.sample(i, t, state, 0.0, t)
            log.append((i, t, tuple(np.asarray(state).tolist())))

        def many(rows, t, states, tracks=tracks, rec=rec, log=log, runs=runs):
            assert np.unique(rows).size == rows.size  # distinct vehicles per call
            runs.append(rows.size)
            tracks.add_many(rows, t, states)
            rec.sample_many(rows, t, states, 0.0, t)
            log.extend(zip(rows.tolist(), t.tolist(), map(tuple, states.tolist()), strict=True))

        p = cls(
            SimClock(DT),
            tracks,
            DT,
            one,
            lambda t, late: None,
            lockstep=True,
            lead=1,
            horizon=3,
            ingest_many=many if ingest_many and cls is TickPacer else None,
        )
        assert p.buffering
        out.append((p, tracks, rec, log, runs))
    return out


@pytest.mark.parametrize("ingest_many", [True, False])
@pytest.mark.parametrize(("n", "seed"), [(1, 0), (5, 1), (300, 2)])
def test_the_jitter_buffer_in_arrays_releases_what_the_heap_did(n, seed, ingest_many):
    """Batches and single samples interleaved, late and out-of-order arrivals, a vehicle
    twice in the held set, equal times of different vehicles, vehicles that never send,
    duplicate samples, releases on and off the step grid."""
    rng = np.random.default_rng(seed)
    (po, to, ro, lo, _), (pn, tn, rn, ln, runs) = _pacers(n, ingest_many)
    silent = rng.random(n) < 0.2
    for k in range(60):
        t_step = k * DT
        for _ in range(int(rng.integers(1, 4))):  # some arrival batches per step
            rows = rng.permutation(np.flatnonzero(~silent))[: int(rng.integers(0, n + 1))]
            late = rng.integers(0, 4, rows.size) * (rng.random(rows.size) < 0.3)
            t = t_step - late * DT
            states = rng.normal(size=(rows.size, 6)) * 10
            for p in (po, pn):
                p.sample_many(rows.copy(), t.copy(), states.copy())
        if rng.random() < 0.5 and (~silent).any():  # the per-frame path in between
            i = int(rng.choice(np.flatnonzero(~silent)))
            x = rng.normal(size=6)
            for p in (po, pn):
                p.sample(i, t_step - DT, x.copy())
        upto = t_step - 3 * DT + (rng.random() < 0.2) * 0.5 * DT
        for p in (po, pn):
            p.release(upto)
        assert ln == lo
        assert pn._newest_sample == po._newest_sample
        assert np.array_equal(pn._arrived, po._arrived)
        assert np.array_equal(pn._gave_up, po._gave_up)
        assert pn.held == len(po._heap)
    assert lo, "samples were released"
    assert np.array_equal(tn.times, to.times) and np.array_equal(tn.states, to.states)
    for name in ("_last_t", "_last_s", "_last_own"):
        assert np.array_equal(getattr(rn, name), getattr(ro, name), equal_nan=True)
    cat = [[np.concatenate([p[j] for p in r._pairs]) for j in range(3)] for r in (ro, rn)]
    assert all(np.array_equal(a, b) for a, b in zip(*cat, strict=True))
    if ingest_many and n > 5:
        assert len(runs) < len(lo) / 10  # in runs, not sample by sample


def test_the_copters_climb_rates_are_picked_by_mask_as_by_the_dict():
    """FleetLinks._send_ardupilot's rows of ``climb_up`` for the ArduCopter vehicles of a
    mixed fleet (PX4 and ArduCopter interleaved, vehicles left out of ``idx``)."""
    from gcs.service.dialect import Dialect
    from gcs.service.rxtable import DIALECTS

    n = 40
    rng = np.random.default_rng(5)
    svc = FormationService(synthetic(n, seed=0), ServiceOptions(), SimClock(DT))
    fleet = svc.fleet
    fleet.table = LinkTable([GateBounds.from_limits(svc.scenario.limits)] * n)
    fleet.table.dialect[:] = np.where(
        rng.random(n) < 0.5, DIALECTS.index(Dialect.ARDUCOPTER), DIALECTS.index(Dialect.PX4)
    )
    got = []
    fleet._sp_encoder.encode = lambda fields, **kw: got.append(fields) or kw["channels"]
    fleet._send_rows = lambda batch, rows: None
    for _ in range(5):
        idx = np.flatnonzero(rng.random(n) < 0.7)
        refs = rng.normal(size=(n, 3))
        climb_up = rng.normal(size=idx.size)
        got.clear()
        fleet.send_setpoints(1.0, refs, idx, np.zeros(n), {"z": refs[idx, 2]}, False, climb_up)
        copters = fleet._split(idx)[Dialect.ARDUCOPTER]
        row = {i: j for j, i in enumerate(idx.tolist())}  # the old lookup
        want = np.asarray(climb_up)[[row[i] for i in copters.tolist()]]
        assert np.array_equal(got[0]["vz"], -want) and want.size > 0


# --- session 14: the snapshot's vehicles as columns, and its readers --------------------
def old_frame(st, events, counters):
    """gcs.web.frames.frame, verbatim (over VehicleHealth objects)."""
    from collections import Counter

    from gcs.web.frames import (
        MAX_EDGES,
        MAX_EVENTS,
        MAX_LINK_ROWS,
        MAX_VEHICLES,
        STALE_AGE_S,
        _r,
        _stride,
    )

    """The page's view of ``st`` (see the module docstring). ``events``: the newest
    operator events (:class:`EventLog`); ``counters``: refused input by kind beyond the
    snapshot's own (uploads)."""
    vs = st.vehicles
    n = len(vs)
    step = _stride(n, MAX_VEHICLES)
    shown = range(0, n, step)
    targets = st.targets_m
    nan3 = (math.nan, math.nan, math.nan)
    rows = np.array(
        [
            (*(vs[i].position_m or nan3), *(vs[i].velocity_mps or nan3)[:2],
             *(targets[i] if i < len(targets) else nan3))
            for i in shown
        ],
        dtype=float,
    ).reshape(-1, 8).round(2)  # fmt: skip
    vehicles = [
        [
            vs[i].sysid,
            int(vs[i].alive),
            vs[i].mode or "",
            *(x if math.isfinite(x) else None for x in row),
        ]
        for i, row in zip(shown, rows.tolist(), strict=True)
    ]
    age = {v.sysid: v.link_age_s for v in vs}
    # one pass, then set lookups (stale() is asked ~30 times per vehicle at 1000 vehicles)
    fresh = {v.sysid for v in vs if v.alive and v.link_age_s <= STALE_AGE_S}

    def stale(sysid: int) -> bool:
        return sysid not in fresh

    sent = {vs[i].sysid for i in shown}
    inner = [e for e in st.edges if e.src in sent and e.dst in sent]
    edges = []
    for e in inner[:: _stride(len(inner), MAX_EDGES)][:MAX_EDGES]:
        # what the receiver's law sees: the emulated τ_ij, or older telemetry (as MQTT)
        delay = max(e.delay_s, 0.0, age.get(e.src, 0.0))
        edges.append([e.src, e.dst, _r(1e3 * delay, 1), int(stale(e.src))])
    heard = [v for v in vs if math.isfinite(v.link_age_s)]
    heard.sort(key=lambda v: (not stale(v.sysid), -v.link_age_s))  # stale, then oldest first
    links = [
        [
            v.sysid,
            _r(1e3 * max(0.0, v.link_age_s), 1),
            _r(100 * v.loss_fraction, 2),
            v.rejected,
            v.reboots,
            int(stale(v.sysid)),
        ]
        for v in heard[:MAX_LINK_ROWS]
    ]
    m = st.metrics
    refused = dict(st.telemetry_rejected)
    refused["setpoints_guarded"] = st.setpoints_guarded
    refused.update(counters)
    return {
        "now_s": _r(st.now_s, 3),
        "mission": st.mission,
        "flying": st.flying,
        "mission_time_s": _r(st.mission_time_s, 2),
        "phase_index": st.phase_index,
        "topology": st.topology,
        "hold": st.operator_hold,
        "stopped_by": st.stopped_by,
        "n": n,
        "stride": step,
        "vehicles": vehicles,
        "leader": None if st.leader_m is None else [_r(x) for x in st.leader_m],
        "edges": edges,
        "edges_total": len(st.edges),
        "links": links,
        "stale_links": sum(stale(v.sysid) for v in vs),
        "online": sum(v.alive for v in vs),
        "modes": dict(Counter(v.mode or "unknown" for v in vs)),
        "metrics": None
        if m is None
        else [
            _r(m.t_s, 3),
            _r(m.formation_error_m, 4),
            _r(m.velocity_error_mps, 4),
            _r(m.altitude_error_m, 4),
        ],
        "refused": refused,
        "control_ticks": st.control_ticks,
        "skipped_ticks": st.skipped_ticks,
        "offboard_losses": st.offboard_losses,
        "events": events[-MAX_EVENTS:],
    }


def old_mqtt_state(self) -> dict:
    st = self.svc.status()
    return {
        "status": "online",
        "mission": st.mission,
        "phase": "flying" if st.flying else "connecting",
        "phase_index": st.phase_index,
        "topology": st.topology,
        "vehicles": [v.sysid for v in st.vehicles],
        "vehicles_online": [v.sysid for v in st.vehicles if v.alive],  # the old property
        "mission_time_s": st.mission_time_s,
    }


def old_mqtt_telemetry(self) -> list[tuple[int, dict]]:
    out = []
    for v in self.svc.status().vehicles:
        if not v.heard:
            continue
        p, vel = v.position_m, v.velocity_mps
        # (session 15: a heard vehicle whose state is not finite is left out; its NaN
        # made json.dumps raise and ended the bridge's session, tests/test_mqtt_telemetry.py)
        if not (np.isfinite(p).all() and np.isfinite(vel).all()):
            continue
        out.append(
            (
                v.sysid,
                {
                    "t_s": v.sample_time_s,
                    "sysid": v.sysid,
                    "position_m": [round(x, 3) for x in p],
                    "velocity_mps": [round(x, 3) for x in vel],
                    "heading_deg": round(math.degrees(math.atan2(vel[1], vel[0])), 2),
                    "speed_mps": round(math.hypot(vel[0], vel[1]), 3),
                    # never negative: see docs/service.md, "Clocks"
                    "link_age_s": round(max(0.0, v.link_age_s), 4),
                },
            )
        )
    return out


def old_mqtt_metrics(self) -> dict | None:
    st = self.svc.status()
    m = st.metrics
    if m is None:
        return None
    links = [
        {
            "sysid": v.sysid,
            "age_s": round(max(0.0, v.link_age_s), 4),
            "loss_fraction": round(v.loss_fraction, 4),
            "rejected": v.rejected,
            "reboots": v.reboots,
        }
        for v in st.vehicles
        if math.isfinite(v.link_age_s)
    ]
    link_age = {lk["sysid"]: lk["age_s"] for lk in links}
    # what the receiver's law sees: the emulated τ_ij, or older telemetry
    edges = [
        {
            "from": e.src,
            "to": e.dst,
            "delay_s": round(max(e.delay_s, link_age.get(e.src, 0)), 4),
        }
        for e in st.edges
    ]
    return {
        "t_s": m.t_s,
        "formation_error_m": m.formation_error_m,
        "velocity_error_mps": m.velocity_error_mps,
        "altitude_error_m": m.altitude_error_m,
        "topology": st.topology,
        "links": links,
        "edges": edges,
        "telemetry_rejected": dict(st.telemetry_rejected),
        "setpoints_guarded": st.setpoints_guarded,
    }


def _odd_status(n: int, seed: int) -> ServiceStatus:
    """A snapshot from objects (as the agents' supervisor gives one) with what the
    service's never has: repeated system ids, ages at the stale bound, NaN and negative
    ages, positions without velocities' NaNs, more targets than vehicles."""
    rng = np.random.default_rng(seed)
    modes = [None, "OFFBOARD", "HOLD"] + (["", "unknown"] if seed % 2 else [])
    vehicles = []
    for k in range(n):
        heard = rng.random() < 0.8
        age = float(rng.choice([0.5, 0.04, -0.01, math.nan, math.inf, 0.9, 0.0, -0.0]))
        vehicles.append(
            VehicleHealth(
                sysid=int(rng.integers(1, max(2, n // 2))),  # repeats
                alive=bool(rng.random() < 0.7),
                sample_time_s=float(rng.normal()) if heard else -math.inf,
                position_m=tuple(rng.normal(0, 500, 3).tolist()) if heard else None,
                velocity_mps=(float(rng.normal()), math.nan, 1.0) if heard else None,
                link_age_s=age,
                loss_fraction=float(rng.random()),
                rejected=int(rng.integers(0, 4)),
                reboots=int(rng.integers(0, 2)),
                mode=modes[k % len(modes)],
            )
        )
    return ServiceStatus(
        now_s=5.0,
        mission="odd",
        flying=True,
        mission_time_s=4.0,
        phase_index=0,
        topology="ring",
        vehicles=tuple(vehicles),
        metrics=None,
        edges=tuple(EdgeDelay(1 + k % 5, 1 + (k + 1) % 5, 0.01 * k) for k in range(3 * n)),
        telemetry_rejected=(),
        setpoints_guarded=0,
        control_ticks=1,
        skipped_ticks=0,
        stopped_by=None,
        targets_m=tuple((float(k), 0.0, 1.0) for k in range(n + 3)),
    )


def _statuses(n: int, seed: int) -> list[ServiceStatus]:
    svc = _linked_service(n, seed)
    out = [svc.status()]
    svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
    svc.rec.metrics(svc.tracks, svc.scenario, svc.ctl, 0.0, 0.0, 0.0)
    out.append(svc.status())
    out.append(FormationService(_scenario(n, seed), ServiceOptions(), SimClock(DT)).status())
    out.append(_odd_status(n, seed))
    return out


@pytest.mark.parametrize(("n", "seed"), [(2, 4), (3, 0), (9, 1), (120, 2), (1000, 3)])
def test_the_live_views_frame_from_columns_is_the_frame_from_objects(n, seed):
    from gcs.web.frames import frame

    for st in _statuses(n, seed):
        events = [{"t": 1.0, "kind": "x"}] * 50
        old = old_frame(st, events, {"uploads_refused_http": 2})
        new = frame(st, events, {"uploads_refused_http": 2})
        assert _same(new, old)  # key by key, types included (JSON: 1 is not true)
        assert new["links"] or not np.isfinite(st.vehicles.link_age_s).any()


@pytest.mark.parametrize(("n", "seed"), [(2, 0), (9, 1), (120, 2), (1000, 3)])
def test_the_mqtt_topics_from_columns_are_the_topics_from_objects(n, seed):
    from gcs.service.mqtt import MqttBridge

    def bridge_of(st):
        """The bridge's methods over a service whose every read is of ``st``."""
        from gcs.service.status import FleetKinematics

        vs = st.vehicles
        k = FleetKinematics(
            vs.sysid, vs.sample_time_s, vs.position_m, vs.velocity_mps, vs.link_age_s
        )
        svc = types.SimpleNamespace(
            status=lambda: st,
            kinematics=lambda: k,
            link_report=st.link_report,
            flight_state=st.flight_state,
        )
        bridge = types.SimpleNamespace(svc=svc)
        bridge.metrics_message = lambda: MqttBridge.metrics_message(bridge)
        bridge.telemetry_columns = lambda: MqttBridge.telemetry_columns(bridge)
        return bridge

    for st in _statuses(n, seed)[:3]:  # the service's (positions exactly where heard)
        bridge = bridge_of(st)
        assert _same(MqttBridge.state(bridge), old_mqtt_state(bridge))
        assert _same(MqttBridge.telemetry(bridge), old_mqtt_telemetry(bridge))
        assert _same(MqttBridge.metrics(bridge), old_mqtt_metrics(bridge))
    bridge = bridge_of(_odd_status(n, seed))
    assert _same(MqttBridge.state(bridge), old_mqtt_state(bridge))


def test_the_snapshots_vehicles_are_built_only_when_read_and_keep_their_instant():
    from gcs.service.status import FleetHealth

    n = 50
    svc = _linked_service(n, 5)
    st = svc.status()
    vs = st.vehicles
    assert isinstance(vs, FleetHealth) and len(vs) == n
    assert all(v is None for v in vs._built)  # nothing built for a count
    assert st.vehicles_online == [v.sysid for v in old_vehicles(svc)[0] if v.alive]
    assert sum(v is not None for v in vs._built) == 0
    ref = old_vehicles(svc)[0]
    # the tracks move on after the snapshot: what it says stays what it was then
    svc.tracks.add_many(np.arange(n), np.full(n, 9.0), np.ones((n, 6)))
    svc.clock.advance(50)
    assert _same(vs[-1], ref[-1]) and _same(vs[3], ref[3])
    assert sum(v is not None for v in vs._built) == 2
    assert vs[3] is vs[3]  # built once
    assert _same(list(vs[2:9:3]), list(ref[2:9:3])) and vs[5:2] == ()
    assert _same(list(vs), list(ref))
    # equality as a tuple's (NaN fields: equal only as the same objects)
    assert vs == tuple(vs) and FleetHealth.of(ref) == tuple(ref) and FleetHealth.of(ref) != vs
    assert hash(FleetHealth.of(ref[:1])) == hash(tuple(ref[:1]))
    with pytest.raises(IndexError):
        vs[n]
    with pytest.raises(IndexError):
        vs[-n - 1]
    with pytest.raises(ValueError):
        vs.alive[0] = False  # read-only columns
    assert not FleetHealth.of(()) and st.vehicles.sysid.tolist() == list(svc.scenario.vehicle_ids)

    # the edges likewise: none built for a count, the objects of the loop before when read
    from gcs.service.status import EdgeDelays

    svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
    st = svc.status()
    es = st.edges
    _, ref_edges = old_vehicles(svc)
    assert isinstance(es, EdgeDelays) and len(es) == len(ref_edges) > 0
    assert all(e is None for e in es._built)
    assert list(es) == list(ref_edges) and es == tuple(ref_edges) and es[-1] == ref_edges[-1]
    assert all(type(a.src) is type(b.src) is int for a, b in zip(es, ref_edges, strict=True))
    assert es[1:3] == tuple(ref_edges[1:3]) and EdgeDelays.of(ref_edges) == es
    assert hash(es) == hash(tuple(ref_edges)) and EdgeDelays.of(()) == ()
    with pytest.raises(IndexError):
        es[len(es)]
    with pytest.raises(ValueError):
        EdgeDelays([1, 2], [3], [0.0, 0.1])


def old_status(self) -> ServiceStatus:
    """FormationService.status of session 13, verbatim (its VehicleHealth objects all
    built at once). A frozen snapshot of the service now (mission, health, errors, counters): the
    one interface of the MQTT bridge and of the demo's progress line."""
    now = self.clock.now()
    sc = self.scenario
    ctl = self.ctl
    tau = self.mission_time()
    alive = self.health.peek(now)  # read only: the ticks apply the hysteresis
    times = self.tracks.latest_time
    states = self.tracks.latest_state()
    links = self.links
    cols = old_vehicle_columns(self, now, alive, times, states, links)
    vehicles = tuple(VehicleHealth(*v) for v in zip(*cols, strict=True))
    edges = []
    leader, targets = None, ()
    if ctl is not None and tau is not None:
        xi0 = ctl.reference.leader(np.array([tau]))[0]
        leader = (float(xi0[0]), float(xi0[1]), float(xi0[2]))
        tg = xi0 + sc.formations[sc.phase_at(tau).formation]
        targets = tuple(map(tuple, tg.tolist()))
        e = ctl.edges
        ages = ctl.row_ages(tau)
        w = ctl.links(tau).weights[:, 0]
        r = np.flatnonzero((w > 0) & ~e.is_self)
        ids = np.asarray(sc.vehicle_ids)
        edges = [
            EdgeDelay(*x)
            for x in zip(
                ids[e.src[r]].tolist(), ids[e.dst[r]].tolist(), ages[r].tolist(), strict=True
            )
        ]
    return ServiceStatus(
        now_s=now,
        mission=sc.name,
        flying=self.t0 is not None,
        mission_time_s=tau,
        phase_index=sc.phases.index(sc.phase_at(tau)) if tau is not None else None,
        topology=ctl.topology_at(tau) if ctl is not None and tau is not None else None,
        vehicles=vehicles,
        metrics=self.rec.latest(),
        edges=tuple(edges),
        telemetry_rejected=tuple(self.rejected_totals().items()),
        setpoints_guarded=self.guard.total(),
        control_ticks=self.rec.ticks,
        skipped_ticks=self.rec.skipped_ticks,
        stopped_by=self.stopped_by,
        operator_hold=self.held,
        leader_m=leader,
        targets_m=targets,
        events=tuple(dict(e) for e in self.rec.events[-EVENTS_KEPT:]),
        events_total=len(self.rec.events),
        offboard_losses=self.rec.offboard_losses,
    )


def old_vehicle_columns(self, now, alive, times, states, links) -> tuple:
    """The fields of every vehicle's :class:`VehicleHealth`, in their order, as (n,)
    lists (from the fleet's arrays, no per-vehicle arithmetic; issue 12)."""
    n = self.n
    heard = np.isfinite(times)
    pos = states[:, :3].tolist()
    vel = states[:, 3:].tolist()
    hd = heard.tolist()
    position = [tuple(p) if h else None for p, h in zip(pos, hd, strict=True)]
    velocity = [tuple(v) if h else None for v, h in zip(vel, hd, strict=True)]
    table = self.fleet.table
    if len(links) == n and table is not None:
        # VehicleLink.lost, unique_frames and rejected, read from the table for all
        sq = table.seq
        lost = np.where(sq.has, np.maximum(0, sq.newest - sq.first + 1 - sq.unique), 0)
        loss = (lost / np.maximum(1, sq.unique + lost)).tolist()
        rejected = table.gate.counts[:, 1:].sum(axis=1).tolist()
        reboots = [len(lk.reboot_times) for lk in links]
        # a mode's name from a dict: Enum.name is a descriptor call per vehicle
        names = service_mod._MODE_NAMES
        modes = [None if (m := lk.status.mode) is None else names.get(m) or m.name for lk in links]
    else:
        loss, rejected, reboots, modes = [0.0] * n, [0] * n, [0] * n, [None] * n
    return (
        list(self.scenario.vehicle_ids),
        alive.astype(bool).tolist(),
        times.astype(float).tolist(),
        position,
        velocity,
        (now - times).tolist(),
        loss,
        rejected,
        reboots,
        modes,
    )


@pytest.mark.parametrize(("n", "seed"), [(2, 0), (9, 1), (120, 2), (600, 3)])
def test_the_snapshot_of_columns_is_the_snapshot_of_session_13(n, seed):
    svc = _linked_service(n, seed)
    for flying in (False, True):
        if flying:
            svc.tick.take_over(svc.clock.now() - 0.1, 0.0)
        new, old = svc.status(), old_status(svc)
        assert _same(list(new.vehicles), list(old.vehicles))
        for f in dataclasses.fields(ServiceStatus):
            if f.name != "vehicles":
                assert _same(getattr(new, f.name), getattr(old, f.name)), f.name


def test_the_mode_counts_in_c_are_the_counts_of_the_names():
    from collections import Counter
    from itertools import product

    from gcs.web.frames import _mode_counts

    names = [None, "", "unknown", "HOLD", "OFFBOARD"]
    for k in range(4):
        for modes in product(names, repeat=k):
            want = dict(Counter(m or "unknown" for m in modes))
            got = _mode_counts(modes)
            assert got == want and list(got) == list(want), modes


def old_timesync_answer(self, sent: float, remote: float, now: float) -> None:
    """VehicleLink._timesync_answer before session 14, verbatim."""
    if not math.isfinite(remote) or now < sent:
        return
    if getattr(self.timesync, "fixed", False):
        # one clock by construction (lockstep): nothing to estimate or re-synchronise;
        # a raw offset only says how far the followed clock lagged the fleet then
        self.timesync.add(sent, remote, now)
        return
    offset = remote - 0.5 * (sent + now)
    est = self.timesync.offset if self.timesync.ready else None
    last = self._clock_last
    evidence = (
        self._clock_run >= self.reboot.evidence_samples
        and last is not None
        and self.reboot.fits(last[0], last[1], offset)
    )
    verdict = self.reboot.exchange(offset, est, evidence)
    if verdict == "ok":
        self.timesync.add(sent, remote, now)
    elif verdict == "outlier":
        self.resync_wanted = True  # confirm or refute it quickly
        self._refuse("timesync", f"offset {offset:.3f} s against {est:.3f} s")
    else:
        self._resynchronise(sent, remote, now, offset - (est or 0.0), verdict == "reboot")


def _clock_view(lk, resets) -> tuple:
    ts = lk.timesync
    return repr(
        (
            ts.ready,
            ts.offset if ts.ready else None,
            ts.jumps,
            list(ts._samples),
            lk.resync_wanted,
            dict(lk.rejected),
            lk.reboot_times,
            lk.resyncs,
            lk.home_open,
            lk.home_wanted,
            lk.reboot._pending,
            lk.reboot.reboots,
            lk._clock_run,
            lk._clock_last,
            lk._last_good_t,
            resets,
        )
    )


@pytest.mark.parametrize("seed", range(12))
def test_the_timesync_verdict_reads_the_evidence_only_where_it_counts(seed):
    """The answer's verdict with the position stream's evidence read only for a jump is
    the verdict that read it for every answer: in line, outliers, reboots (backwards
    jumps confirmed by a second answer and by the stream), forward jumps, NaN send times
    (a NaN estimate after), infinite answers."""
    sc = _scenario(2, seed)
    clock = SimClock(DT)
    bounds = GateBounds.from_limits(sc.limits)
    rng = np.random.default_rng(seed)
    pair = []
    for _ in range(2):
        table = LinkTable([bounds])
        resets: list = []
        lk = VehicleLink(
            0, 1, None, None, None, clock, None, None, None, table=table, row=0,
            on_reset=lambda i, t, resets=resets: resets.append((i, t)),
        )  # fmt: skip
        pair.append((lk, resets))
    (new, rn), (old, ro) = pair
    off = 100.0
    verdicts = set()
    for k in range(400):
        now = 10.0 + 0.2 * k
        run = int(rng.integers(0, 6))
        w = rng.random()  # the stream's newest refused sample: none, the true clock's, any
        last = (
            None if w < 0.3 else (now + off - 0.05 if w < 0.7 else float(rng.normal(now, 50)), now)
        )
        for lk in (new, old):
            lk._clock_run = run
            lk._clock_last = last
            lk._last_good_t = now - 0.1
        u = rng.random()
        if u < 0.03:
            off += float(
                rng.choice([-17.5, -40.0, -1.5, 1.2, 0.4, 30.0])
            )  # reboots, wrong estimates
        rtt = float(rng.choice([0.004, 0.01, 0.06]))
        sent = now - rtt
        remote = off + now - 0.5 * rtt + float(rng.choice([0.0, 0.002, 0.0, 3.0]))
        if u > 0.98:
            sent = math.nan
        elif u > 0.96:
            remote = math.inf
        new._timesync_answer(sent, remote, now)
        old_timesync_answer(old, sent, remote, now)
        assert _clock_view(new, rn) == _clock_view(old, ro), k
        verdicts.add((len(old.reboot_times), old.resyncs, old.reboot._pending is not None))
    assert old.reboot_times and old.resyncs and len(verdicts) > 3  # the branches were taken


def test_a_refused_positions_warning_is_logged_once_per_link_and_kind_as_before(caplog):
    """The batched path calls a link's once-per-kind warning only for a link not yet told
    of that kind (the table's mirror): the same warnings, in the same order, as calling it
    for every refused sample (under a stall every sample can be refused for its time)."""
    import logging

    from test_rxbatch import ADDR, _Clock, _Fleet

    from protocol.codec import Encoder
    from protocol.messages import LocalPositionNed
    from protocol.udp import Datagram

    n = 30
    rng = np.random.default_rng(7)
    enc = [Encoder(k + 1, 1) for k in range(n)]
    batches = []
    boot = np.full(n, 107_000)
    for _ in range(6):
        batch = []
        for k in rng.permutation(n).tolist():
            boot[k] += 20
            shift = int(rng.choice([0, 0, -60_000, 60_000]))  # fine, far past, far future
            x = float(rng.choice([1.0, 1.0, math.nan]))  # and non-finite
            m = LocalPositionNed(int(boot[k]) + shift, x, 2.0, -3.0, 0.5, 0.0, 0.0)
            batch.append(Datagram(0, enc[k].encode(m), ADDR))
        batches.append(batch)
    runs = []
    for every in (False, True):
        clock = _Clock()
        fleet = _Fleet(n, clock, batched=True)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="gcs.link"):
            for batch in batches:
                if every:  # the call for every refused sample, as before the mirror
                    fleet.table.told[:] = False
                clock.t += 0.02
                fleet.receive(batch)
        told = [sorted(lk._told) for lk in fleet.links]
        runs.append(([r.getMessage() for r in caplog.records], told, fleet.figures()))
        if not every:
            from gcs.service.plausibility import REJECT_KINDS

            mirror = [
                sorted(REJECT_KINDS[j] for j in np.flatnonzero(row)) for row in fleet.table.told
            ]
            assert mirror == told  # the table says what each link was told
    (logs, told, figs), (logs_every, told_every, figs_every) = runs
    assert logs == logs_every and told == told_every and repr(figs) == repr(figs_every)
    assert sum("refused past position" in m for m in logs) >= n // 2  # the kinds occurred
    assert any("refused future position" in m for m in logs)
    assert len(logs) == len(set(logs))  # once per link and kind
