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
from gcs.service.link import VehicleLink
from gcs.service.pacing import TickPacer
from gcs.service.plausibility import REJECT_KINDS, GateBounds
from gcs.service.recorder import Recorder
from gcs.service.rxtable import LinkTable
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.status import EdgeDelay, VehicleHealth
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
