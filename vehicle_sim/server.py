"""Serve a :class:`vehicle_sim.engine.SitlEngine` over UDP: one socket per vehicle, one loop.

Addressing (PX4 SITL style), vehicle index i (sysid i + 1 by default):

* target mode: the socket binds an ephemeral port and sends to ``(host, port + i)``;
  replies come back to that socket (MAVSDK ``udpin://0.0.0.0:port+i``).
* listen mode: the socket binds ``port + i`` and answers whoever talks to it (MAVSDK
  ``udpout://127.0.0.1:port+i``).

* one port for the fleet (``shared=True``, ``--target udpout://HOST:PORT``): one socket
  sends every vehicle's frames to ``target`` (or, with ``listen``, binds that port) and
  answers on it, the way a fleet behind one radio or MAVLink router reaches
  QGroundControl's 14550. A received frame goes to the vehicle its ``target_system``
  names, to every vehicle when it names none (HEARTBEAT, TIMESYNC) or 0; frames for a
  system not in the fleet are counted (``foreign``) and dropped.

* several links in one process (an engine whose :attr:`FleetConfig.links` has L > 1
  links, ``--per-link M``; one port for the fleet only): link c is a shared port of its
  own on ``port + c`` (target or listen), with its own system-id space (the ids of the
  link's vehicles), inbox source, peers and rate limit; its datagrams in and out are
  those one process per link would receive and send, while the physics, telemetry and
  the batched receive run once, vectorised over the whole fleet. It pays the per-step
  fixed cost once for a fleet above 254 vehicles (docs/benchmarks.md).

* packed (``pack_bytes``, ``--pack``; one port for the fleet only): each step's frames of
  the whole fleet go out in as few datagrams as fit ``pack_bytes`` (default 1400, under
  a 1500-byte MTU), each vehicle's datagram whole and in order, instead of one
  ``sendto`` per vehicle (:func:`pack_spans`). MAVLink over UDP allows several frames a
  datagram: every MAVLink parser reads a datagram as a byte stream (pymavlink,
  MAVSDK, QGroundControl, the service's shared port). It saves the kernel's
  per-datagram cost, most of what a large fleet spends.

Either way the vehicle also sends to its peers: a sender becomes a peer only once one
of its datagrams held a valid MAVLink frame (CRC, and signature when signing is on; one
garbage byte earns nothing), at most ``max_peers`` per vehicle, and it is forgotten
after ``peer_timeout`` (10 s) of silence.

The receive task handles at most ``rx_batch`` datagrams, or ``rx_slice`` wall seconds
of work, before it yields to the physics task, so a flood can delay replies but not the
physics step or the telemetry streams; the engine's per-peer work budget
(:class:`vehicle_sim.budget.WorkBudget`) bounds what each sender costs. Before each step
(out of lockstep) the physics task lets the receive task take what already waits in the
inbox, at most ``rx_drain`` wall seconds (:meth:`SitlServer._drain_inbox`), so a fleet
running behind applies a setpoint in the step it arrived for even behind a burst of
commands, and a flood still cannot hold the step back for longer than that.

Setpoints first under a backlog (``rx_reorder``, on by default; out of lockstep, PX4
vehicles, no signing): when more than one receive batch waits in the inbox, the receive
task first takes every waiting datagram made only of setpoints
(SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, :func:`setpoint_datagrams`), wherever it
waits, and then the rest in its order (:meth:`SitlServer._setpoints_first`). A fleet
starved of CPU then keeps its setpoint streams fresh behind a burst of commands instead
of failing safe (or refusing OFFBOARD) for setpoints that all arrived in time. The rule,
and why a PX4 would accept it:

* a setpoint only ever moves *ahead* of commands, parameter requests, heartbeats queued
  before it, never behind anything: every setpoint that preceded a DO_SET_MODE OFFBOARD
  on the wire is applied before it, so the command sees the stream that preceded it (and
  perhaps a newer setpoint: PX4's MAVLink receiver publishes a setpoint the moment it
  reads it, while a command waits in the commander's queue and is judged against the
  newest setpoint when its turn comes, so a setpoint read while a command waits counts
  for it there too);
* setpoints keep their wire order among themselves and every one is checked, counted and
  charged to its sender's work budget as before (the newest of a vehicle wins, as in
  order: a setpoint is state, not an event); the rest keeps its order too;
* what can differ from wire order is only what depends on the mode at the moment a
  setpoint is stored: this simulator takes a setpoint's yaw only in OFFBOARD, so a
  setpoint moved ahead of its vehicle's DO_SET_MODE OFFBOARD gives its yaw with the next
  one (a step later); and, a work budget running out, it is the commands queued ahead
  that are refused rather than the setpoints;
* not for ArduPilot vehicles (ArduPilot takes a setpoint only in GUIDED and handles its
  messages in order: moving one ahead of the mode change would refuse it), not with
  signing (a signed stream's timestamps must rise in order: the commands moved behind
  would be refused as replays), not in lockstep (its results stay those of wire order).

One :class:`asyncio.TaskGroup` runs two named tasks: ``sitl-physics`` steps the engine
at its fixed dt, paced by the :class:`protocol.clock.SimClock` (``speed`` × wall time,
or free-running), and sends what each step produces; ``sitl-rx`` drains the shared
inbox and answers. :meth:`SitlServer.stop` (or cancelling ``run``) ends both.

In lockstep (an engine built with ``lockstep=True``) the physics task additionally waits,
before every step, until each coupled vehicle has the service's setpoint for that step
(:class:`vehicle_sim.engine.Lockstep`), at most ``lockstep_timeout`` wall seconds; an
expired wait is counted and that vehicle runs on uncoupled until its next setpoint. Sim
time then only moves when the service has answered, so a loaded machine makes the run
slower, never different. Pacing at ``speed`` still applies as an upper bound.
"""

from __future__ import annotations

import asyncio
import bisect
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from protocol import framebatch as fb
from protocol.clock import WallClock
from protocol.codec import frame_spans, message_id, target_offset
from protocol.udp import Address, Datagram, Inbox, UdpEndpoint
from vehicle_sim.engine import BATCHED_MSGIDS, RxResult, SitlEngine, StepOutput

__all__ = ["DEFAULT_PACK_BYTES", "ServerStats", "SitlServer", "pack_spans", "setpoint_datagrams"]

log = logging.getLogger("vehicle_sim")


DEFAULT_PACK_BYTES = 1400
"""Payload bound of a packed datagram (bytes): 1500-byte Ethernet MTU less IP/UDP
headers (28), with room for tunnels and VPN overhead."""
MIN_PACK_BYTES = 280
"""The smallest bound accepted: one MAVLink 2 frame of any message (12 + 255 + 13)."""
_HDR_BYTES = 12  # a MAVLink 2 frame's header and CRC
_BROADCAST = -2  # a frame for every vehicle (target system 0, or a message without one)
_SETPOINT_LOCAL_ID = message_id("SET_POSITION_TARGET_LOCAL_NED")
_SETPOINT_IDS = np.array(
    sorted(
        message_id(m) for m in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
    ),
    dtype=np.int64,
)
"""The offboard setpoints the receive task may take ahead of a backlog (``rx_reorder``)."""
_BATCHED = frozenset(BATCHED_MSGIDS.tolist())
_BATCH_BYTES = 512
"""A shared port's batch of fewer bytes (a few frames) goes frame by frame: the numpy
path's fixed cost is worth it from about ten frames on."""


def pack_spans(offsets: np.ndarray, limit: int) -> list[tuple[int, int]]:
    """(start, end) byte ranges that cut datagrams ``offsets`` (k + 1 offsets of k
    datagrams laid end to end) into packed datagrams of at most ``limit`` bytes, each
    datagram whole and in order (one alone when it is longer than ``limit``)."""
    off = np.asarray(offsets, dtype=np.int64).tolist()  # bisect on a list: no numpy call each
    last = len(off) - 1
    out: list[tuple[int, int]] = []
    i = 0
    while i < last:
        j = bisect.bisect_right(off, off[i] + limit) - 1
        j = min(max(j, i + 1), last)
        out.append((off[i], off[j]))
        i = j
    return out


def setpoint_datagrams(datas: list[bytes], jit: ModuleType | None = None) -> list[bool]:
    """Per datagram of ``datas``, whether it is made only of whole unsigned MAVLink 2
    frames of offboard setpoints (:data:`_SETPOINT_IDS`; several packed: the service's
    way), read from their headers in a few numpy passes over the packed batch: the walk
    of frames of one length (:func:`_uniform_walk`, or ``jit``'s, :mod:`protocol.encodejit`),
    what a batch of the service's setpoints is, else :func:`protocol.framebatch.walk`.
    Nothing is verified but the framing: the CRC, the target, the budget are the receive
    path's, as for any datagram."""
    if not datas:
        return []
    buf, starts, ends = fb.pack(datas)
    w = (jit.uniform_walk if jit is not None else _uniform_walk)(buf, starts, ends)
    if w is None:
        w = fb.walk(buf, starts, ends)
    setpoint = (w.msgid == _SETPOINT_IDS[0]) | (w.msgid == _SETPOINT_IDS[1])
    keep = w.ok.copy()
    keep[w.dg[~setpoint]] = False
    return keep.tolist()


def _uniform_walk(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> fb.FrameWalk | None:
    """:func:`protocol.framebatch.walk` of a batch whose datagrams are all whole unsigned
    MAVLink 2 frames of one length (a service's packed setpoints), in a fixed number of
    numpy steps; None when the batch is not like that (then walk it frame by frame)."""
    first = int(starts[0])
    size = _HDR_BYTES + int(buf[first + 1])
    lens = ends - starts
    count = lens // size
    if (lens % size).any() or not count.all():
        return None
    total = int(count.sum())
    dg = np.repeat(np.arange(starts.size), count)
    before = np.cumsum(count) - count
    start = starts[dg] + (np.arange(total) - before[dg]) * size
    if not (
        (buf[start] == 0xFD).all()
        and (buf[start + 1] == size - _HDR_BYTES).all()
        and not buf[start + 2].any()
    ):
        return None
    msgid = (
        buf[start + 7].astype(np.int64)
        | (buf[start + 8].astype(np.int64) << 8)
        | (buf[start + 9].astype(np.int64) << 16)
    )
    return fb.FrameWalk(
        np.ones(starts.size, dtype=bool),
        start,
        dg,
        np.full(total, size - _HDR_BYTES, dtype=np.int64),
        buf[start + 4].astype(np.int64),
        buf[start + 5].astype(np.int64),
        buf[start + 6].astype(np.int64),
        msgid,
    )


def _ensure_fd_limit(needed: int) -> None:
    """Raise the soft open-files limit towards ``needed`` (one socket per vehicle)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not a Unix
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        new = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        if new < needed:
            log.warning("open-files limit %d is below the %d sockets needed", new, needed)


_SETTLE_ITERATIONS = 32
"""Lockstep: at most this many event-loop turns given to in-flight datagrams before each
step."""

_SETTLE_IDLE_TURNS = 3
"""Lockstep: the settle ends early after this many turns in a row in which the event loop
had nothing else to run (no callback queued, no socket readable, no timer due): then no
datagram is in flight inside the process, and further turns would run nothing. Each turn
polls the sockets, so a datagram sent by a callback of one idle turn makes the next one
busy. Ending there instead of always giving 32 turns took a lockstep step from ~40 loop
turns to ~10 (docs/benchmarks.md, "Lockstep network demo")."""


def _loop_idle(loop: asyncio.AbstractEventLoop) -> bool | None:
    """Whether the running event loop has no callback queued besides the caller's (called
    right after an ``asyncio.sleep(0)`` returns, its I/O and due timers of the turn are
    queued behind the caller); None where the loop does not show its queue."""
    ready = getattr(loop, "_ready", None)  # CPython's BaseEventLoop keeps a deque
    return None if ready is None else not ready


async def settle() -> int:
    """Give the event loop turns until it is idle (:data:`_SETTLE_IDLE_TURNS` in a row) or
    :data:`_SETTLE_ITERATIONS` have passed; returns the turns given."""
    loop = asyncio.get_running_loop()
    idle = 0
    for turn in range(1, _SETTLE_ITERATIONS + 1):
        await asyncio.sleep(0)
        quiet = _loop_idle(loop)
        if quiet is None:
            continue  # a loop that hides its queue: all the turns
        idle = idle + 1 if quiet else 0
        if idle >= _SETTLE_IDLE_TURNS:
            return turn
    return _SETTLE_ITERATIONS


class _StopError(Exception):
    """Raised inside the task group to end it on :meth:`SitlServer.stop`."""


@dataclass(frozen=True)
class ServerStats:
    """Pacing figures of a run (wall seconds, sim seconds)."""

    steps: int
    sim_time: float
    wall_time: float
    overruns: int
    lag: float
    rejected: Mapping[str, int] = field(default_factory=dict)
    """Refused/dropped input by kind: the engine's :meth:`rx_stats`, the transport's
    floods (``transport_dropped``) and refused would-be peers (``peers_refused``)."""
    lockstep_timeouts: int = 0
    lockstep_late: int = 0
    setpoints_first: int = 0
    """Setpoint datagrams the receive task took ahead of a backlog (``rx_reorder``)."""

    @property
    def real_time_factor(self) -> float:
        """Sim seconds per wall second achieved."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else 0.0


class SitlServer:
    """UDP front end of an engine (see the module docstring).

    Args:
        engine: the fleet.
        target: ``(host, base_port)`` for target mode (default 127.0.0.1:14540).
        listen: ``(bind_host, base_port)`` for listen mode instead.
        bind_host: local address of the sockets in target mode.
        wall: the wall clock (pacing, peer expiry).
        queue_limit: datagrams held per vehicle before a flood is dropped.
        rx_rate, rx_burst: per-vehicle receive rate limit (datagrams per wall second and
            burst); beyond it datagrams are dropped and counted (SIM_RX_DROPPED).
        peer_timeout: s of silence after which a peer stops receiving streams.
        max_peers: peers per vehicle.
        rx_batch: datagrams handled per receive-loop iteration before yielding.
        rx_slice: wall seconds of receive work per iteration before yielding.
        lockstep_timeout: in lockstep, the longest wait (wall s) for a step's setpoints.
        rx_drain: out of lockstep, the longest a step waits (wall s) for the receive task
            to take the datagrams already received (:meth:`_drain_inbox`).
        shared: one socket for the whole fleet (see the module docstring); its queue, rate
            limit and burst are those of a vehicle times the fleet size.
        pack_bytes: with ``shared``, pack each step's datagrams into datagrams of at most
            this many bytes (None: one datagram per vehicle and message burst).
        batched_rx: with ``shared``, take the setpoints of a batch of received datagrams
            in one numpy pass (:meth:`_receive_shared`), and its commands, parameter reads,
            HEARTBEATs and TIMESYNCs for many vehicles at once
            (:meth:`SitlEngine.receive_frames`); False: frame by frame, the reference the
            tests compare it with.
        rx_reorder: under a backlog of more than ``rx_batch`` datagrams, take the
            waiting setpoints before the commands queued ahead of them (see the module
            docstring; only out of lockstep, without signing, for an all-PX4 fleet).
    """

    def __init__(
        self,
        engine: SitlEngine,
        *,
        target: Address | None = None,
        listen: Address | None = None,
        bind_host: str = "0.0.0.0",
        wall: WallClock | None = None,
        queue_limit: int = 256,
        rx_rate: float | None = 2000.0,
        rx_burst: float = 200.0,
        peer_timeout: float = 10.0,
        max_peers: int = 8,
        rx_batch: int = 64,
        rx_slice: float = 0.005,
        lockstep_timeout: float = 5.0,
        rx_drain: float = 0.01,
        shared: bool = False,
        pack_bytes: int | None = None,
        batched_rx: bool = True,
        rx_reorder: bool = True,
    ) -> None:
        if pack_bytes is not None:
            if not shared:
                raise ValueError(
                    "packing needs the fleet on one port (--target udpout://HOST:PORT or "
                    "--listen udpin://HOST:PORT)"
                )
            if not MIN_PACK_BYTES <= pack_bytes <= 65507:
                raise ValueError(f"pack size must be {MIN_PACK_BYTES}..65507 bytes")
        self.pack_bytes = pack_bytes
        if target is not None and listen is not None:
            raise ValueError("give target or listen, not both")
        if target is None and listen is None:
            target = ("127.0.0.1", 14540)
        self.engine = engine
        self.target = target
        self.listen = listen
        self.bind_host = bind_host
        self.wall = wall if wall is not None else engine.clock.wall
        self.shared = bool(shared)
        self.spans = engine.config.link_spans
        """(start, stop) vehicle indices of each link (one span: one link)."""
        if len(self.spans) > 1 and not self.shared:
            raise ValueError(
                "several links need the fleet on one port per link (--target udpout://HOST:PORT "
                "or --listen udpin://HOST:PORT)"
            )
        per_link = max(b - a for a, b in self.spans) if self.shared else 1
        self.inbox = Inbox(queue_limit * (engine.n if self.shared else 1))
        if rx_rate is not None:
            rx_rate *= per_link
        rx_burst *= per_link
        self.foreign = 0
        """Shared port: frames for a system id not on their link (dropped)."""
        sids = engine.sysids.tolist()
        self._index = [{int(sids[k]): k for k in range(a, b)} for a, b in self.spans]
        """Shared port: per link (the datagram's source), each system id's vehicle."""
        self._k_of = np.full((len(self.spans), 256), -1, dtype=np.int64)
        """Shared port: per link, each system id's vehicle (-1: not on the link,
        _BROADCAST for 0)."""
        for c, index in enumerate(self._index):
            for sid, k in index.items():
                self._k_of[c, sid] = k
        self._k_of[:, 0] = _BROADCAST
        self.batched_rx = bool(batched_rx)
        self._everyone = [list(range(a, b)) for a, b in self.spans]
        if max_peers < 1 or rx_batch < 1 or not rx_slice > 0 or not peer_timeout > 0:
            raise ValueError("max_peers, rx_batch, rx_slice and peer_timeout must be > 0")
        self._rx = {
            "rx_rate": rx_rate,
            "rx_burst": rx_burst,
            "learn_peers": False,
            "max_peers": max_peers,
            "peer_timeout": peer_timeout,
        }
        self.rx_batch = rx_batch
        self._closed_counts = [0, 0]  # transport drops, refused peers of closed endpoints
        self.rx_slice = rx_slice
        self.endpoints: list[UdpEndpoint] = []
        self._stop = asyncio.Event()
        self._t0_wall = 0.0
        self._t0_step = 0
        self.ready = asyncio.Event()
        if not lockstep_timeout > 0:
            raise ValueError("lockstep_timeout must be > 0 s")
        self.lockstep_timeout = float(lockstep_timeout)
        if not rx_drain >= 0:
            raise ValueError("rx_drain must be >= 0 s")
        self.rx_drain = float(rx_drain)
        self._received = asyncio.Event()  # set by the receive task after every batch
        self.rx_reorder = bool(rx_reorder) and (
            engine.lockstep is None and engine.personality is None and engine.signer is None
        )
        """Setpoints first under a backlog: asked for, and the fleet one it applies to."""
        self.setpoints_first = 0
        """Setpoint datagrams taken ahead of a backlog (:meth:`_setpoints_first`)."""

    # -- lifecycle -----------------------------------------------------------------------
    async def open(self) -> None:
        """Open one socket per vehicle (idempotent)."""
        if self.endpoints:
            return
        _ensure_fd_limit(self.engine.n + 64)
        try:
            if self.shared:
                for c, (a, b) in enumerate(self.spans):
                    ep = await UdpEndpoint.open(
                        bind=(self.listen[0], self.listen[1] + c)
                        if self.listen is not None
                        else (self.bind_host, 0),
                        target=None
                        if self.target is None
                        else (self.target[0], self.target[1] + c),
                        inbox=self.inbox,
                        source=c,
                        clock=self.wall,
                        buffer_bytes=4 << 20,
                        read_budget=1024,
                        **self._rx,
                    )
                    self.endpoints.extend([ep] * (b - a))
                log.info(
                    "%d vehicles on %s, %s",
                    self.engine.n,
                    "one port" if len(self.spans) == 1 else f"{len(self.spans)} links, a port each",
                    f"target {self.target[0]}:{self.target[1]}"
                    if self.target
                    else f"listen {self.listen[0]}:{self.listen[1]}",  # type: ignore[index]
                )
                return
            for i in range(self.engine.n):
                if self.target is not None:
                    ep = await UdpEndpoint.open(
                        bind=(self.bind_host, 0),
                        target=(self.target[0], self.target[1] + i),
                        inbox=self.inbox,
                        source=i,
                        clock=self.wall,
                        **self._rx,
                    )
                else:
                    assert self.listen is not None
                    ep = await UdpEndpoint.open(
                        bind=(self.listen[0], self.listen[1] + i),
                        inbox=self.inbox,
                        source=i,
                        clock=self.wall,
                        **self._rx,
                    )
                self.endpoints.append(ep)
        except OSError:
            self.close()
            raise
        mode = (
            f"target {self.target[0]}:{self.target[1]}+i"
            if self.target
            else (
                f"listen {self.listen[0]}:{self.listen[1]}+i"  # type: ignore[index]
            )
        )
        log.info("%d vehicles, %s", self.engine.n, mode)

    def close(self) -> None:
        for ep in dict.fromkeys(self.endpoints):  # a shared port once
            self._closed_counts[0] += ep.stats.rx_lost
            self._closed_counts[1] += ep.stats.peers_refused
            ep.close()
        self.endpoints = []

    def stop(self) -> None:
        """Ask :meth:`run` to return."""
        self._stop.set()

    async def run(self) -> None:
        """Serve until :meth:`stop` is called (or the task is cancelled)."""
        await self.open()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._physics(), name="sitl-physics")
                tg.create_task(self._receive(), name="sitl-rx")
                tg.create_task(self._wait_stop(), name="sitl-stop")
        except* _StopError:
            pass
        finally:
            self.close()

    async def _wait_stop(self) -> None:
        await self._stop.wait()
        raise _StopError

    # -- tasks ---------------------------------------------------------------------------
    def send_step(self, out: StepOutput) -> None:
        """Send what one step produced (:meth:`SitlEngine.step`), each datagram on its
        vehicle's endpoint."""
        eps = self.endpoints
        if self.shared and eps:
            # one socket per link: each link's datagrams to its destinations in one call
            # (the same datagrams in the same order as one send() each)
            if len(self.spans) == 1:
                self._send_link(0, out, 0, len(out.vehicles), out.events)
                return
            cuts = np.searchsorted(out.vehicles, [a for a, _ in self.spans[1:]]).tolist()
            lo = [0, *cuts]
            hi = [*cuts, len(out.vehicles)]
            for c, (a, b) in enumerate(self.spans):
                events = tuple(e for e in out.events if a <= e[0] < b)
                if lo[c] < hi[c] or events:
                    self._send_link(c, out, lo[c], hi[c], events)
            return
        for k, d in out.datagrams():
            eps[k].send(d)

    def _send_link(
        self, c: int, out: StepOutput, lo: int, hi: int, events: Sequence[tuple[int, bytes]]
    ) -> None:
        """Link c's part of a step: telemetry datagrams ``lo:hi`` of ``out``, then
        ``events``, packed or one by one."""
        ep = self.endpoints[self.spans[c][0]]
        mv = memoryview(out.data)
        off = out.offsets[lo : hi + 1]
        if self.pack_bytes is not None:
            ep.send_many(self._packed(mv, off, events))
            return
        o = off.tolist()
        ep.send_many([*(mv[o[j] : o[j + 1]] for j in range(len(o) - 1)), *(d for _, d in events)])

    def _packed(
        self, mv: memoryview, offsets: np.ndarray, events: Sequence[tuple[int, bytes]]
    ) -> list[memoryview | bytes]:
        """One link's datagrams of a step packed (:func:`pack_spans`): the telemetry
        (``offsets`` into ``mv``), then the events (replies, in order) joined up to the
        same bound."""
        limit = self.pack_bytes
        assert limit is not None
        jit = self.engine.encode_jit
        spans = jit.pack_spans(offsets, limit) if jit is not None else pack_spans(offsets, limit)
        dgs: list[memoryview | bytes] = [mv[a:b] for a, b in spans]
        cur: list[bytes] = []
        size = 0
        for _, d in events:
            if cur and size + len(d) > limit:
                dgs.append(b"".join(cur))
                cur, size = [], 0
            cur.append(d)
            size += len(d)
        if cur:
            dgs.append(b"".join(cur))
        return dgs

    async def _physics(self) -> None:
        eng = self.engine
        clock = eng.clock
        clock.anchor()
        self._t0_wall = self.wall.now()
        self._t0_step = clock.step
        next_sync = clock.step
        self.ready.set()
        ls = eng.lockstep
        speed = clock.speed
        while True:
            if ls is not None:
                # lockstep: at most real time while nobody drives the fleet (the service
                # connects on its timeouts in sim time), `speed` once one vehicle is coupled
                want = speed if ls.coupled.any() else min(speed, 1.0)
                if want != clock.speed:
                    clock.speed = want
                    clock.anchor()
            due = clock.steps_due(max_steps=50)
            if due == 0:
                await clock.pace()
                continue
            for _ in range(due):
                if eng.lockstep is not None:
                    await self._await_setpoints()
                else:
                    await self._drain_inbox()
                self.send_step(eng.step())
                if clock.step >= next_sync:
                    next_sync = clock.step + max(1, round(1.0 / clock.dt))
                    for i, ep in enumerate(self.endpoints):
                        eng.set_dropped(i, ep.stats.rx_lost)
                await asyncio.sleep(0)  # serve the receive task between catch-up steps

    async def _drain_inbox(self) -> int:
        """Before a step: give the receive task turns while datagrams already received wait
        in the inbox, at most ``rx_drain`` wall seconds; returns the turns given.

        The receive task takes one batch (``rx_batch`` datagrams) a turn, and a fleet
        behind its schedule runs its steps back to back with a turn between two: a burst
        queued ahead of the setpoints (a service's engage commands for 1000 vehicles, 2000
        datagrams) then held the setpoints back for 30 steps of sim time, past PX4's
        0.5 s offboard-loss timeout, and the vehicles failed safe although every setpoint
        had arrived in time (docs/benchmarks.md, "One fleet process for 1000 vehicles
        through the engage burst"). Draining first applies what arrived before the step
        in the step it arrived for; the bound keeps a flood from stopping the physics.
        With ``rx_reorder`` the first of those turns takes the waiting setpoints ahead of
        the rest (:meth:`_setpoints_first`), so a drain cut short by its bound has still
        applied them (docs/benchmarks.md, "Setpoints first behind a backlog")."""
        inbox = self.inbox
        if not inbox.pending():
            return 0
        deadline = self.wall.now() + self.rx_drain
        turns = 0
        while inbox.pending() and self.wall.now() < deadline:
            await asyncio.sleep(0)
            turns += 1
        return turns

    async def _await_setpoints(self) -> None:
        """Lockstep: wait until every coupled vehicle has its setpoint for the coming step,
        at most ``lockstep_timeout`` wall seconds (then the laggards are decoupled)."""
        eng = self.engine
        # let datagrams already sent on loopback (the service's next setpoints, passing
        # through an in-process link emulator) be read before sim time moves on, so the
        # emulator stamps them with the step they were sent in
        await settle()
        missing = eng.lockstep_missing()
        if not missing.size:
            return
        deadline = self.wall.now() + self.lockstep_timeout
        while missing.size:
            left = deadline - self.wall.now()
            if left <= 0:
                assert eng.lockstep is not None
                eng.lockstep.expire(missing)
                log.warning(
                    "lockstep: no setpoint for step %d from the service within %.2f s for "
                    "vehicles %s; they run uncoupled until their next setpoint",
                    eng.clock.step,
                    self.lockstep_timeout,
                    eng.sysids[missing].tolist(),
                )
                return
            self._received.clear()
            try:
                async with asyncio.timeout(left):
                    await self._received.wait()
            except TimeoutError:
                pass
            missing = eng.lockstep_missing()

    async def _receive(self) -> None:
        while True:
            if self.rx_reorder and self.inbox.pending() > self.rx_batch:
                await self._setpoints_first()
            try:
                async with asyncio.timeout(1.0):
                    batch = await self.inbox.get(max_items=self.rx_batch, per_source=8)
            except TimeoutError:
                continue  # nothing received for a second: fine, keep serving
            await self.handle_batch(batch)
            self._received.set()
            await asyncio.sleep(0)  # let the physics task keep its schedule

    async def _setpoints_first(self) -> int:
        """A backlog waits (more than one batch): take the setpoint datagrams among what
        waits (:func:`setpoint_datagrams`; :meth:`protocol.udp.Inbox.pull`, each datagram
        looked at once however long the backlog lasts) and handle them now, in their
        order, ahead of the rest (the rule: the module docstring); returns how many."""
        jit = self.engine.encode_jit
        taken = self.inbox.pull(lambda ds: setpoint_datagrams([d.data for d in ds], jit))
        if taken:
            if not self.setpoints_first:
                log.info(
                    "receive backlog of %d datagrams: setpoints taken ahead of the commands "
                    "queued before them",
                    self.inbox.pending() + len(taken),
                )
            self.setpoints_first += len(taken)
            await self.handle_batch(taken)
        return len(taken)

    async def handle_batch(self, batch: Sequence[Datagram]) -> None:
        """Receive and answer one batch of datagrams (the receive task's work per batch):
        each datagram cut by :meth:`_route` and each part handed to its vehicle, at most
        ``rx_slice`` wall seconds of work between two yields to the physics task. On a
        shared port with ``batched_rx``, runs of packed datagrams take the numpy path
        (:meth:`_receive_shared`) and lone frames for a whole link :meth:`_broadcast`,
        with the same effects."""
        wall = self.wall
        deadline = wall.now() + self.rx_slice
        if self.shared and self.batched_rx and sum(len(d.data) for d in batch) >= _BATCH_BYTES:
            await self._receive_shared(batch, deadline)
            return
        for i, d in enumerate(batch):
            self._datagram(d)
            if i % 8 == 7 and wall.now() > deadline:
                await asyncio.sleep(0)  # out of time: let the physics task run
                deadline = wall.now() + self.rx_slice

    def _datagram(self, d: Datagram) -> None:
        """One datagram to its vehicles (:meth:`_route`), received and answered; on a
        shared port with ``batched_rx``, a lone frame for the whole link (HEARTBEAT,
        TIMESYNC, a command to system 0) of :data:`vehicle_sim.engine.BATCHED_MSGIDS`
        taken for all its vehicles at once (:meth:`_broadcast`), with the same effects."""
        data = d.data
        n = len(data)
        if (
            self.batched_rx
            and self.shared
            and n >= 12
            and data[0] == 0xFD
            and data[2] == 0
            and n == 12 + data[1]
            and len(self._everyone[d.source]) > 1
        ):
            mid = data[7] | (data[8] << 8) | (data[9] << 16)
            if mid in _BATCHED:
                off = target_offset(mid)
                if off is None or off >= data[1] or data[10 + off] == 0:
                    self._broadcast(d)
                    return
        for k, part in self._route(d.source, data):
            self._deliver(k, part, d.addr)

    def _broadcast(self, d: Datagram) -> None:
        """A datagram of one frame for every vehicle of its link (see :meth:`_datagram`):
        :meth:`SitlEngine.receive_frames` for them all, :meth:`_deliver` for what that
        leaves; answered vehicle after vehicle, as :meth:`_route` orders them."""
        ks = self._everyone[d.source]
        buf, starts, _ = fb.pack([d.data])
        m = len(ks)
        taken, results = self.engine.receive_frames(
            np.array(ks, dtype=np.int64),
            buf,
            np.full(m, int(starts[0]), dtype=np.int64),
            np.full(m, d.data[1], dtype=np.int64),
            d.addr,
        )
        got = iter(results)
        for k, t in zip(ks, taken.tolist(), strict=True):
            if t:
                self._reply(k, next(got), d.addr)
            else:
                self._deliver(k, d.data, d.addr)

    def _deliver(self, k: int, data: bytes, addr: Address) -> None:
        """Vehicle k's part ``data`` of a datagram from ``addr``: received, answered."""
        self._reply(k, self.engine.receive_from(k, data, addr), addr)

    def _reply(self, k: int, res: RxResult, addr: Address) -> None:
        """What vehicle k's part of a datagram from ``addr`` produced (``res``): its
        sender made (or kept) a peer, the replies sent."""
        ep = self.endpoints[k]
        # a valid frame makes (or keeps) its sender a peer; nothing else does
        known = ep.add_peer(addr) if res.messages else addr in ep.destinations()
        for reply in res.replies:
            ep.send(reply)
            if not known:
                ep.send_to(reply, addr)

    async def _receive_shared(self, batch: Sequence[Datagram], deadline: float) -> None:
        """A shared port's batch: what the per-frame loop does (:meth:`_route`, then each
        part to its vehicle), with the setpoints of runs of packed datagrams taken in one
        numpy pass (see :meth:`_run`)."""
        wall = self.wall
        datas = [d.data for d in batch]
        buf, starts, ends = fb.pack(datas)
        jit = self.engine.encode_jit
        w = (jit.uniform_walk if jit is not None else _uniform_walk)(buf, starts, ends)
        if w is None:
            w = fb.walk(buf, starts, ends)
        msgids, inv = np.unique(w.msgid, return_inverse=True)
        offs = [target_offset(int(m)) for m in msgids.tolist()]
        off = np.array([-1 if o is None else o for o in offs], dtype=np.int64)[inv.reshape(-1)]
        has = (off >= 0) & (off < w.plen)
        target = np.where(has, buf[w.start + 10 + np.maximum(off, 0)], 0)
        if len(self.spans) == 1:
            k_of = self._k_of[0, target]
        else:  # each frame's vehicle on the link its datagram came in on
            link = np.fromiter((d.source for d in batch), dtype=np.int64, count=len(batch))
            k_of = self._k_of[link[w.dg], target]
        # a datagram of whole unsigned MAVLink 2 frames, none for every vehicle, may join a
        # run; anything else goes through _route as a datagram of its own
        run_ok = w.ok.copy()
        run_ok[w.dg[k_of == _BROADCAST]] = False
        run: list[int] = []
        for i, ok in enumerate(run_ok.tolist()):
            if ok:
                run.append(i)
                continue
            if run:
                deadline = await self._runs(batch, buf, starts, w, k_of, run, deadline)
                run = []
            self._datagram(batch[i])
            if wall.now() > deadline:
                await asyncio.sleep(0)  # out of time: let the physics task run
                deadline = wall.now() + self.rx_slice
        if run:
            await self._runs(batch, buf, starts, w, k_of, run, deadline)

    async def _runs(self, batch, buf, starts, w, k_of, run: list[int], deadline: float) -> float:
        """:meth:`_run` for each piece of ``run`` (:meth:`_cut_runs`), yielding to the
        physics task between pieces once ``deadline`` (wall s) has passed; the new one."""
        for piece in self._cut_runs(w, k_of, run):
            self._run(batch, buf, starts, w, k_of, piece)
            if self.wall.now() > deadline:
                await asyncio.sleep(0)
                deadline = self.wall.now() + self.rx_slice
        return deadline

    def _cut_runs(self, w: fb.FrameWalk, k_of: np.ndarray, run: list[int]) -> list[list[int]]:
        """``run`` cut before each datagram that holds a frame for a vehicle an earlier
        datagram of the same piece had one for (a backlog of several steps' setpoints
        makes pieces of one step each), unless that frame and all the vehicle's earlier
        ones in the piece are of :data:`vehicle_sim.engine.BATCHED_MSGIDS` (a vehicle's
        commands one after the other: :meth:`_run` takes them in turn)."""
        lo, hi = np.searchsorted(w.dg, (run[0], run[-1] + 1)).tolist()
        ks = k_of[lo:hi]
        if not ks.size or np.bincount(ks[ks >= 0], minlength=1).max() <= 1:
            return [run]  # no vehicle twice: one piece
        lone = np.isin(w.msgid[lo:hi], BATCHED_MSGIDS)
        bounds = (np.searchsorted(w.dg, np.array([*run, run[-1] + 1]), side="left") - lo).tolist()
        seen = np.zeros(self.engine.n, dtype=bool)  # a frame in the piece
        other = np.zeros(self.engine.n, dtype=bool)  # a frame of another kind in the piece
        pieces: list[list[int]] = [[]]
        marked: list[np.ndarray] = []
        for j, i in enumerate(run):
            sl = slice(bounds[j], bounds[j + 1])
            mine = ks[sl] >= 0
            kc = ks[sl][mine & lone[sl]]
            ko = ks[sl][mine & ~lone[sl]]
            if seen[ko].any() or other[kc].any():
                for m in marked:
                    seen[m] = other[m] = False
                marked = []
                pieces.append([])
            seen[kc] = seen[ko] = other[ko] = True
            marked += [kc, ko]
            pieces[-1].append(i)
        return [p for p in pieces if p]

    def _run(
        self,
        batch: Sequence[Datagram],
        buf: np.ndarray,
        starts: np.ndarray,
        w: fb.FrameWalk,
        k_of: np.ndarray,
        run: list[int],
    ) -> None:
        """Datagrams ``run`` of ``batch`` (walked whole by ``w``; ``k_of`` each frame's vehicle,
        -1 for another system's): a vehicle with one SET_POSITION_TARGET_LOCAL_NED in the
        whole run takes :meth:`SitlEngine.receive_setpoints`, one with one frame of
        :data:`vehicle_sim.engine.BATCHED_MSGIDS` (a command, a parameter read)
        :meth:`SitlEngine.receive_frames`, answered in the order of the frames; every
        other frame (other
        messages, vehicles with several frames, what that refuses) goes to its vehicle as
        :meth:`_route` would cut it, datagram after datagram, each vehicle's frames in
        their order. Frames for a system not in the fleet are counted and dropped."""
        eng = self.engine
        lo, hi = np.searchsorted(w.dg, (run[0], run[-1] + 1)).tolist()  # run: consecutive
        fr = np.arange(lo, hi)
        fk = k_of[lo:hi]
        mine = fk >= 0
        if not mine.all():
            self.foreign += int(fr.size - mine.sum())
            fr, fk = fr[mine], fk[mine]
        once = np.bincount(fk, minlength=eng.n)[fk] == 1
        single = once & (w.msgid[fr] == _SETPOINT_LOCAL_ID)
        lone = self._lone_frames(w, fr, fk, len(batch))
        taken = np.zeros(fr.size, dtype=bool)
        done: dict[int, RxResult] = {}  # frame -> what receive_frames made of it
        told = np.zeros(len(batch), dtype=np.int64)  # decoded messages taken, per datagram
        addrs = [batch[i].addr for i in run]
        peers = list(dict.fromkeys(addrs))
        self._take_frames(batch, buf, w, fr, fk, lone, run, len(peers) > 1, done)
        sel = np.flatnonzero(single)
        if sel.size:
            f = fr[sel]
            if len(peers) == 1:
                took, msgs = eng.receive_setpoints(fk[sel], buf, w.start[f], w.plen[f], peers[0])
            else:  # several senders (a link each): one pass, each frame charged to its own
                of = {a: g for g, a in enumerate(peers)}
                group = np.zeros(len(batch), dtype=np.int64)
                group[run] = [of[a] for a in addrs]
                took, msgs = eng.receive_setpoints(
                    fk[sel], buf, w.start[f], w.plen[f], peers, group[w.dg[f]]
                )
            taken[sel] = took
            told += np.bincount(w.dg[f[msgs]], minlength=len(batch))
        rest = fr[~taken]
        rest_k = fk[~taken]
        cuts = np.searchsorted(w.dg[rest], [*run, run[-1] + 1]).tolist() if rest.size else None
        peered: set[tuple[int, Address]] = set()
        for j, i in enumerate(run):
            d = batch[i]
            if cuts is not None and cuts[j] < cuts[j + 1]:
                mine = slice(cuts[j], cuts[j + 1])
                data = d.data
                parts: dict[int, list[bytes] | RxResult] = {}
                for k, f, a, pl in zip(
                    rest_k[mine].tolist(),
                    rest[mine].tolist(),
                    (w.start[rest[mine]] - starts[i]).tolist(),
                    w.plen[rest[mine]].tolist(),
                    strict=True,
                ):
                    res = done.get(f)
                    if res is not None:  # taken by receive_frames: answered in its turn
                        parts[k] = res
                    else:
                        parts.setdefault(k, []).append(data[a : a + _HDR_BYTES + pl])  # type: ignore[union-attr]
                for k, part in parts.items():
                    if isinstance(part, RxResult):
                        self._reply(k, part, d.addr)
                    else:
                        self._deliver(k, b"".join(part), d.addr)
            if told[i] and (d.source, d.addr) not in peered:
                ep = self.endpoints[self.spans[d.source][0]]
                for _ in range(int(told[i])):
                    if ep.add_peer(d.addr):
                        # the peer is in the table: further calls (for this datagram or
                        # the run's later ones) would only refresh it, microseconds later
                        peered.add((d.source, d.addr))
                        break

    @staticmethod
    def _lone_frames(w: fb.FrameWalk, fr: np.ndarray, fk: np.ndarray, dgs: int) -> np.ndarray:
        """(F,) the frames ``fr`` (of vehicles ``fk``) :meth:`_take_frames` may take: of
        :data:`vehicle_sim.engine.BATCHED_MSGIDS`, of a vehicle with no frame of another
        kind among ``fr`` and none other in the same datagram (each its own datagram to
        the vehicle, as :meth:`_route` cuts it)."""
        cmd = np.isin(w.msgid[fr], BATCHED_MSGIDS)
        if not cmd.any():
            return cmd
        n = int(fk.max()) + 1
        other = np.bincount(fk[~cmd], minlength=n)[fk] > 0
        _, inv, cnt = np.unique(fk * dgs + w.dg[fr], return_inverse=True, return_counts=True)
        return cmd & ~other & (cnt[inv.reshape(-1)] == 1)

    def _take_frames(
        self,
        batch: Sequence[Datagram],
        buf: np.ndarray,
        w: fb.FrameWalk,
        fr: np.ndarray,
        fk: np.ndarray,
        lone: np.ndarray,
        run: list[int],
        several: bool,
        done: dict[int, RxResult],
    ) -> None:
        """:meth:`SitlEngine.receive_frames` for the ``lone`` frames of ``fr``: in turns, the
        first such frame of each vehicle, then the second, ..., per sender; a vehicle whose
        frame it leaves has that and its later frames go frame by frame (so each vehicle's
        frames are still handled in their order). What it made of each frame goes to
        ``done``."""
        sel = np.flatnonzero(lone)
        if not sel.size:
            return
        ks = fk[sel]
        order = np.argsort(ks, kind="stable")
        first = np.r_[True, ks[order][1:] != ks[order][:-1]]
        group_start = np.maximum.accumulate(np.where(first, np.arange(order.size), 0))
        turn = np.empty(sel.size, dtype=np.int64)
        turn[order] = np.arange(order.size) - group_start  # the vehicle's n-th such frame
        left = np.zeros(self.engine.n, dtype=bool)  # vehicles whose frame was not taken
        eng = self.engine
        for t in range(int(turn.max()) + 1):
            now = sel[turn == t]
            if t:
                now = now[~left[fk[now]]]
            addrs = [batch[i].addr for i in w.dg[fr[now]].tolist()] if several else None
            for addr in dict.fromkeys(addrs) if addrs else (batch[run[0]].addr,):
                part = now if addrs is None else now[[a == addr for a in addrs]]
                if not part.size:
                    continue
                f = fr[part]
                took, results = eng.receive_frames(fk[part], buf, w.start[f], w.plen[f], addr)
                done.update(zip(f[took].tolist(), results, strict=True))
                left[fk[part[~took]]] = True

    def _route(self, source: int, data: bytes) -> list[tuple[int, bytes]]:
        """(vehicle, bytes) pairs a datagram of ``source`` is for: its own vehicle on a
        port of its own; on a shared port, by each frame's target system among the
        vehicles of link ``source``."""
        if not self.shared:
            return [(source, data)]
        n = len(data)
        if n >= 12 and data[0] == 0xFD and n == 12 + data[1] + (13 if data[2] & 1 else 0):
            # one MAVLink 2 frame: read its target from the header and payload
            off = target_offset(data[7] | (data[8] << 8) | (data[9] << 16))
            target = data[10 + off] if off is not None and off < data[1] else 0
            return self._to(source, target, data, 1)
        spans, junk = frame_spans(data)
        if junk and not spans:
            return [(k, data) for k in self._everyone[source]]  # each counts it malformed
        out: dict[int, list[bytes]] = {}
        for sp in spans:
            for k, frame in self._to(source, sp.target, data[sp.start : sp.end], 1):
                out.setdefault(k, []).append(frame)
        return [(k, b"".join(frames)) for k, frames in out.items()]

    def _to(self, link: int, target: int, data: bytes, frames: int) -> list[tuple[int, bytes]]:
        if target == 0:
            return [(k, data) for k in self._everyone[link]]
        k = self._index[link].get(target)
        if k is None:
            self.foreign += frames
            return []
        return [(k, data)]

    # -- figures -------------------------------------------------------------------------
    def stats(self) -> ServerStats:
        clock = self.engine.clock
        steps = clock.step - self._t0_step
        return ServerStats(
            steps=steps,
            sim_time=steps * clock.dt,
            wall_time=self.wall.now() - self._t0_wall,
            overruns=clock.overruns,
            lag=clock.lag(),
            rejected={
                **self.engine.rx_stats(),
                "transport_dropped": self._closed_counts[0]
                + sum(ep.stats.rx_lost for ep in dict.fromkeys(self.endpoints)),
                "peers_refused": self._closed_counts[1]
                + sum(ep.stats.peers_refused for ep in dict.fromkeys(self.endpoints)),
                "foreign": self.foreign,
            },
            lockstep_timeouts=0 if self.engine.lockstep is None else self.engine.lockstep.timeouts,
            lockstep_late=0 if self.engine.lockstep is None else self.engine.lockstep.late,
            setpoints_first=self.setpoints_first,
        )
