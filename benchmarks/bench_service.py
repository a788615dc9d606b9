"""How many vehicles one formation-service process flies at 50 Hz, against a stock
pymavlink service doing the transport part of the same job, in the same run.

    .venv/bin/python benchmarks/bench_service.py --sizes 300 600 1000 --seconds 10 \
        --json service.json

For each fleet size N, a ``vehicle_sim`` subprocess flies a synthetic ring fleet in real
time with a 50 Hz physics step and 50 Hz LOCAL_POSITION_NED, links of up to 250 vehicles
(MAVLink system ids are 1..254 per link), each link's fleet sent from one socket to one
UDP port of the service (``--target udpout://127.0.0.1:PORT``; the service takes each
port with ``udpin://``, demultiplexing by system id; N > 250 runs over ceil(N / 250) such
links, mapped like a mission's ``fleet.links``): one process for all the links
(``vehicle_sim --per-link 250``), or with ``--fleet-layout processes`` one per link.

``--pack`` (the default; ``--no-pack`` to turn it off): the fleet processes run with
``vehicle_sim --pack``, each step's frames of a process's fleet in datagrams of up to
1400 bytes rather than one datagram per vehicle. It is on by default because the
benchmark measures the service, and on this 2-core machine the unpacked fleet's
``sendto`` per vehicle took most of a core at 1000 vehicles before the service got any;
packing is what a fleet behind one radio or router may do, and every MAVLink parser
(the pymavlink baseline's ``parse_buffer`` included) reads it. ``fleet_cpu_ms_per_step``
(per size): the fleet processes' CPU per 20 ms step over the flight.

``--fleet-only``: no service; the fleet processes stream to ports this script drains,
once unpacked and once packed per size, and their CPU time per 20 ms step (total and per
250 vehicles), per step the fleet really ran (counted in its LOCAL_POSITION_NED frames;
a starved fleet runs behind real time), datagrams per step and bytes per datagram are
printed (the fleet's sending cost alone: nothing to receive). With ``--feed`` (packed
only) this script plays the service's part on the wire: every vehicle a packed
SET_POSITION_TARGET_LOCAL_NED every 20 ms and the engage burst (one DO_SET_MODE OFFBOARD
and one PARAM_REQUEST_READ COM_OF_LOSS_T a vehicle, once), and it reports how many
vehicles fly OFFBOARD at the end (they leave it when setpoints stop), the COMMAND_ACKs and
PARAM_VALUEs that came back and the wall ms from the burst to the last of them;
``--fleet-profile PREFIX`` writes each fleet process's cProfile (CPU time);
``--fleet-log PREFIX`` keeps each fleet process's log (``PREFIX-N-C.log``) and counts the
vehicles' failsafes ("offboard signal lost") and OFFBOARD refusals ("Offboard denied") in
it, and the setpoint datagrams the fleet took ahead of a receive backlog; ``--no-rx-reorder``
runs the fleet with ``SitlServer(rx_reorder=False)`` (setpoints in wire order behind a
backlog, as before session 15).

* **ours**: :class:`gcs.service.service.FormationService` in this process on the wall
  clock, 50 Hz control tick, the full pipeline (decode, plausibility gate, tracks, lag
  estimation, model replay, consensus, projection, inversion, the last guard, one batched
  setpoint encode, metrics).
* **baseline_pymavlink**: a fresh fleet of the same size against a service built on stock
  pymavlink (``pymavlink.dialects.v20.common.MAVLink.parse_buffer`` on every datagram,
  ``set_position_target_local_ned_encode(...).pack`` per vehicle; no ``mavutil``) on the
  same asyncio loop: it receives every vehicle's LOCAL_POSITION_NED into per-vehicle arrays
  and every 20 ms sends each vehicle a SET_POSITION_TARGET_LOCAL_NED (its own velocity and
  altitude back: no control law, no gate, no tracks).

Reported per size (``--json FILE``: a list, one object per size): ``ticks``,
``skipped`` (control ticks missed because the process fell behind), ``tick_p50_ms`` /
``tick_p99_ms`` (wall time of one tick's work), ``rx_dropped`` (datagrams dropped at the
service's queue plus those the kernel dropped on its sockets), ``samples_hz`` (position
samples received per vehicle per second of the measured window), ``cpu`` (the service
process's CPU share) and the same figures for ``baseline_pymavlink``. Ours also has
``robust_p50_ms`` / ``robust_p99_ms`` (the timing-robust projection,
:func:`gcs.core.robust.project_robust`, timed around each call while it runs as always)
and ``tick_wo_robust_p50_ms`` / ``tick_wo_robust_p99_ms`` (each tick minus its
projection: the rest of the pipeline), and ``rx_batched`` / ``rx_per_frame`` (datagrams
the batched receive path took, and those it left to the per-frame path). From takeover to
the end of the flight: ``flight_cpu_ms_per_step`` (this process's CPU per 20 ms step
slot), of it ``tick_cpu_ms_per_step`` (the control ticks'),
``outside_tick_cpu_ms_per_step`` (the rest: receive, the loop, the periodic tasks) and
``rx_cpu_ms_per_step`` (the receive path alone), with ``rx_batches_per_step`` and
``rx_datagrams_per_batch``.

``--sample PREFIX``: a sampling CPU profile of ours in flight, written to
``PREFIX-N.txt`` (the functions by CPU ms per 20 ms step, inclusive and their own, and
the stacks collapsed, each frame with its line: ``f@line;g@line count``). A SIGPROF
timer (process CPU time, every ``--sample-ms``; the kernel's tick, 4 ms here, at the
finest) records the Python stack it interrupts; unlike cProfile it does not
weigh each Python call with the profiler's own cost (which inflated the per-message
Python paths several times over), and a numpy or compiled call counts in its caller.

``--trace PREFIX``: every control tick of ours in flight, one row of ``PREFIX-N.csv``
(:class:`_Tracer`): the service's own wall time of the tick (``rec_wall_ms``, what
``tick_p99_ms`` is the percentile of), the wall and this thread's CPU time around it, its
wait on the run queue while runnable (``/proc/thread-self/schedstat``: preempted by another
process or the kernel), the garbage collector's passes in it (wall and CPU ms, the oldest
generation), page faults and context switches, whether it switched topology and how many
ticks since the last switch, the robust projection's ms, and since the tick before what
the receive path took and how late the tick woke; the JSON gets a summary (``trace``).
The probes cost ~10 µs a tick, inside the measure. ``--gc-between-ticks`` /
``--no-gc-between-ticks``: the service's ``gc_between_ticks`` option
(:mod:`gcs.service.gcpolicy`; without either, the service's default).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import re
import resource
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # ports.py: the tests' free port blocks

from ports import free_port_block  # noqa: E402

import gcs.core.controller as controller_mod  # noqa: E402
from fcbase.errors import LinkTimeoutError  # noqa: E402
from gcs.mission.synthetic import synthetic  # noqa: E402
from gcs.service.service import FormationService, ServiceOptions  # noqa: E402
from protocol.clock import WallClock  # noqa: E402

CHUNK = 250
DT = 0.02
LAYOUT = {"fleet_processes": False}
"""``--fleet-layout`` (set once by :func:`main`): ``processes``, one ``vehicle_sim``
process per link of 250 (the layout before ``vehicle_sim --per-link``), or ``one``, one
process serving every link, link c on port base + c (``--per-link 250``)."""


class _Timed:
    """A function with the wall time of each call kept in ``calls`` (s)."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.calls: list[float] = []

    def __call__(self, *a, **kw):
        w0 = time.perf_counter()
        try:
            return self.fn(*a, **kw)
        finally:
            self.calls.append(time.perf_counter() - w0)


class _CpuTimed:
    """A method with this process's CPU time over its calls summed while ``on``."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.on = False
        self.cpu = 0.0
        self.calls = 0
        self.items = 0

    def __call__(self, *a):
        if not self.on:
            return self.fn(*a)
        c0 = time.process_time()
        try:
            return self.fn(*a)
        finally:
            self.cpu += time.process_time() - c0
            self.calls += 1
            self.items += len(a[0]) if a and hasattr(a[0], "__len__") else 0


class _Sampler:
    """A sampling CPU profiler: every ``interval`` s of this process's CPU time (SIGPROF),
    the Python stack the signal interrupts is counted."""

    def __init__(self, interval: float = 0.0005) -> None:
        self.interval = interval
        self.stacks: dict[tuple, int] = {}
        self.cpu0 = 0.0
        self.cpu = 0.0

    def _hit(self, signum, frame) -> None:
        codes = []
        while frame is not None:
            codes.append((frame.f_code, frame.f_lineno))
            frame = frame.f_back
        key = tuple(codes)
        self.stacks[key] = self.stacks.get(key, 0) + 1

    def start(self) -> None:
        signal.signal(signal.SIGPROF, self._hit)
        self.cpu0 = time.process_time()
        signal.setitimer(signal.ITIMER_PROF, self.interval, self.interval)

    def stop(self) -> None:
        signal.setitimer(signal.ITIMER_PROF, 0.0, 0.0)
        self.cpu = time.process_time() - self.cpu0

    def report(self, path: str, steps: float) -> None:
        """Write the profile: ms of CPU per step, by function, and the collapsed stacks."""

        def name(c) -> str:
            f = c.co_filename
            f = f[len(str(ROOT)) + 1 :] if f.startswith(str(ROOT)) else Path(f).name
            return f"{f}:{c.co_firstlineno}({c.co_name})"

        total = max(sum(self.stacks.values()), 1)
        ms = 1e3 * self.cpu / total / steps  # CPU ms per step that one sample stands for
        incl: dict[str, int] = {}
        own: dict[str, int] = {}
        collapsed: dict[str, int] = {}
        for codes, k in self.stacks.items():
            names = [name(c) for c, _ in reversed(codes)]
            for nm in set(names):
                incl[nm] = incl.get(nm, 0) + k
            own[names[-1]] = own.get(names[-1], 0) + k
            key = ";".join(f"{name(c)}@{line}" for c, line in reversed(codes))
            collapsed[key] = collapsed.get(key, 0) + k
        lines = [
            f"# {total} samples, {1e3 * self.cpu:.0f} CPU ms over {steps:.0f} steps "
            f"({1e3 * self.cpu / steps:.2f} ms a step); columns: ms a step inclusive, own",
        ]
        for nm, k in sorted(incl.items(), key=lambda kv: -kv[1])[:150]:
            lines.append(f"{k * ms:8.3f} {own.get(nm, 0) * ms:8.3f}  {nm}")
        lines.append("# collapsed stacks")
        lines += [f"{key} {k}" for key, k in sorted(collapsed.items(), key=lambda kv: -kv[1])]
        Path(path).write_text("\n".join(lines) + "\n")


class _Tracer:
    """Every control tick in flight, one row: what its wall time (the service's own
    ``rec.tick_took`` measure, ``rec_wall_ms``) is made of. Around the tick: this
    thread's CPU time (``time.thread_time``), its wait on a run queue while runnable
    (``/proc/thread-self/schedstat``'s second field: preemption by another process or
    the kernel), the cyclic GC's passes in it (``gc.callbacks``: ms and the oldest
    generation), page faults and context switches (``getrusage(RUSAGE_THREAD)``),
    whether the tick switched topology (``ControlTick.topology_switches``) and how many
    ticks since the last switch, the robust projection's wall ms, and since the previous
    tick what the receive path took (batches, datagrams, CPU ms) and how late the tick
    woke (ms after its ``tick_offset`` on the service clock). The probes add ~10 µs to
    the tick they time (two reads of each), inside the service's measure."""

    FIELDS = (
        "tick",
        "rec_wall_ms",
        "wall_ms",
        "cpu_ms",
        "runq_ms",
        "gc_ms",
        "gc_cpu_ms",
        "gc_gen",
        "minflt",
        "majflt",
        "nivcsw",
        "nvcsw",
        "switch",
        "since_switch",
        "robust_ms",
        "rx_batches",
        "rx_datagrams",
        "rx_cpu_ms",
        "wake_late_ms",
    )

    def __init__(self, fn, svc, rx, robust) -> None:
        import gc

        self.fn = fn
        self.svc = svc
        self.rx = rx
        self.robust = robust
        self.on = False
        self.rows: list[tuple] = []
        self._sched = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        self._in_tick = False
        self._gc_t0 = (0.0, 0.0)
        self._gc_ms = [0.0, 0.0]  # wall, CPU
        self._gc_gen = -1
        self.gc_outside = [0, 0.0]  # GC passes between ticks in flight, and their ms
        self.gc_passes = [0, 0, 0]  # GC passes in flight by generation (in ticks or not)
        self.gc_before = [0, 0, 0]  # the same before takeover, and the longest (wall ms)
        self.gc_before_max_ms = 0.0
        self._rx_prev = (0, 0, 0.0)
        self._since = 0
        gc.callbacks.append(self._gc)

    def _gc(self, phase: str, info: dict) -> None:
        if not self.on:
            # before takeover (connect, warm-up, engage): the passes and the longest
            if phase == "start":
                self._gc_t0 = (time.perf_counter(), time.thread_time())
            elif not self.rows:
                ms = 1e3 * (time.perf_counter() - self._gc_t0[0])
                self.gc_before[info["generation"]] += 1
                self.gc_before_max_ms = max(self.gc_before_max_ms, ms)
            return
        if phase == "start":
            self._gc_t0 = (time.perf_counter(), time.thread_time())
            return
        ms = 1e3 * (time.perf_counter() - self._gc_t0[0])
        self.gc_passes[info["generation"]] += 1
        if self._in_tick:
            self._gc_ms[0] += ms
            self._gc_ms[1] += 1e3 * (time.thread_time() - self._gc_t0[1])
            self._gc_gen = max(self._gc_gen, info["generation"])
        else:
            self.gc_outside[0] += 1
            self.gc_outside[1] += ms

    def _runq(self) -> int:
        return int(os.pread(self._sched, 100, 0).split()[1])

    def __call__(self, t):
        if not self.on:
            return self.fn(t)
        svc = self.svc
        late = svc.clock.now() - (t + svc.pacer.tick_offset * svc.scenario.dt)
        rx = (self.rx.calls, self.rx.items, self.rx.cpu)
        sw0 = svc.tick.topology_switches
        nrob = len(self.robust.calls)
        self._gc_ms, self._gc_gen = [0.0, 0.0], -1
        self._in_tick = True
        ru0 = resource.getrusage(resource.RUSAGE_THREAD)
        q0 = self._runq()
        c0 = time.thread_time()
        w0 = time.perf_counter()
        try:
            return self.fn(t)
        finally:
            w1 = time.perf_counter()
            c1 = time.thread_time()
            q1 = self._runq()
            ru1 = resource.getrusage(resource.RUSAGE_THREAD)
            self._in_tick = False
            switched = svc.tick.topology_switches != sw0
            self._since = 0 if switched else self._since + 1
            p = self._rx_prev
            self._rx_prev = rx
            self.rows.append(
                (
                    len(self.rows),
                    1e3 * (w1 - w0),
                    1e3 * (c1 - c0),
                    1e-6 * (q1 - q0),
                    *self._gc_ms,
                    self._gc_gen,
                    ru1.ru_minflt - ru0.ru_minflt,
                    ru1.ru_majflt - ru0.ru_majflt,
                    ru1.ru_nivcsw - ru0.ru_nivcsw,
                    ru1.ru_nvcsw - ru0.ru_nvcsw,
                    int(switched),
                    self._since,
                    1e3 * sum(self.robust.calls[nrob:]),
                    rx[0] - p[0],
                    rx[1] - p[1],
                    1e3 * (rx[2] - p[2]),
                    1e3 * late,
                )
            )

    def report(self, path: str, rec_wall: list[float]) -> dict:
        """Write the rows to ``path`` (CSV) with the service's own wall time per tick
        (``rec_wall``: ``rec.tick_seconds``, one per row) and return a summary: the
        p50/p99 of each column's wall and CPU, and what the ticks above the wall p99 had."""
        import csv
        import gc

        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._gc)
        os.close(self._sched)
        walls = rec_wall[len(rec_wall) - len(self.rows) :]
        rows = [(r[0], 1e3 * w, *r[1:]) for r, w in zip(self.rows, walls, strict=True)]
        with open(path, "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(self.FIELDS)
            out.writerows(rows)
        if not rows:
            return {}
        a = np.array(rows, dtype=float)
        col = {k: a[:, j] for j, k in enumerate(self.FIELDS)}
        wall = col["rec_wall_ms"]
        tail = wall >= np.percentile(wall, 99)
        return {
            "ticks": len(rows),
            "wall_p50_p99": [float(np.percentile(wall, q)) for q in (50, 99)],
            "cpu_p50_p99": [float(np.percentile(col["cpu_ms"], q)) for q in (50, 99)],
            "off_cpu_p50_p99": [
                float(np.percentile(col["wall_ms"] - col["cpu_ms"], q)) for q in (50, 99)
            ],
            "runq_ms_total": float(col["runq_ms"].sum()),
            "ticks_preempted": int((col["nivcsw"] > 0).sum()),
            "gc_ticks": int((col["gc_gen"] >= 0).sum()),
            "gc_ms_total": float(col["gc_ms"].sum()),
            "gc_outside": list(self.gc_outside),
            "gc_passes_by_generation": list(self.gc_passes),
            "gc_before_takeover": list(self.gc_before),
            "gc_before_takeover_max_ms": self.gc_before_max_ms,
            "gc_tracked_objects_at_end": len(gc.get_objects()),
            "gc_frozen_at_end": gc.get_freeze_count(),
            "switch_ticks": int(col["switch"].sum()),
            "minflt_p50_p99": [float(np.percentile(col["minflt"], q)) for q in (50, 99)],
            "tail": {
                k: [float(v) for v in col[k][tail]]
                for k in ("rec_wall_ms", "cpu_ms", "runq_ms", "gc_ms", "since_switch", "minflt")
            },
        }


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def chunks(n: int) -> list[range]:
    return [range(s, min(n, s + CHUNK)) for s in range(0, n, CHUNK)]


def start_fleet(
    n: int,
    base: int,
    pack: bool = True,
    profile: str | None = None,
    log: str | None = None,
    reorder: bool = True,
) -> list[subprocess.Popen]:
    """One ``vehicle_sim`` process for the fleet, link c of 250 on port base + c
    (``--per-link 250``; with :data:`LAYOUT` ``fleet_processes`` one process per link),
    each link on one port (``--target udpout://``, with ``pack`` ``--pack``: each step's
    frames in datagrams of up to 1400 bytes). The processes build the synthetic fleet in
    code (this script's ``--fleet-worker``) rather than from a mission file: loading a
    100-vehicle synthetic mission took 222 s here (its safety checks), the fleet itself
    well under a second. With ``profile``, process c writes a CPU-time cProfile of its
    run to ``{profile}-{c}.prof`` when it stops; with ``log``, its stderr (the fleet's log)
    goes to ``{log}-{c}.log``; ``reorder`` False: ``SitlServer(rx_reorder=False)``."""
    procs = []
    for c, rows in enumerate(chunks(n) if LAYOUT["fleet_processes"] else [range(n)]):
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--fleet-worker",
                    str(n),
                    str(rows.start),
                    str(rows.stop),
                    f"udpout://127.0.0.1:{base + c}",
                    "pack" if pack else "no-pack",
                    *([f"{profile}-{c}.prof"] if profile else []),
                    *([] if reorder else ["--no-rx-reorder"]),
                ],
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
                stderr=open(f"{log}-{c}.log", "w") if log else subprocess.DEVNULL,  # noqa: SIM115
            )
        )
    return procs


def fleet_worker(
    n: int,
    start: int,
    stop: int,
    url: str,
    pack: bool = True,
    profile: str | None = None,
    reorder: bool = True,
) -> int:
    """Fly rows [start, stop) of the synthetic n-vehicle fleet as ``python -m vehicle_sim
    --target URL --rate LOCAL_POSITION_NED=50 [--pack]`` does (the same engine, server
    and run); with ``profile`` under cProfile (CPU time), written there on SIGTERM;
    ``reorder`` False: the server with ``rx_reorder=False`` (a tree before session 15 has
    no such argument: it is passed only then). At the end the server's count of setpoint
    datagrams taken ahead of a backlog goes to stderr (:data:`_FIRST_LINE`), and what its
    transport dropped (:data:`_DROPPED_LINE`)."""
    import logging

    from protocol.clock import SimClock
    from vehicle_sim.cli import build_parser, endpoints_from_args, serve
    from vehicle_sim.engine import FleetConfig, SitlEngine
    from vehicle_sim.server import SitlServer

    logging.basicConfig(level=logging.WARNING)
    sc = synthetic(n, "ring", duration=60.0, dt=DT)
    rows = list(range(start, stop))
    sc = replace(
        sc,
        vehicle_ids=tuple(k + 1 for k in range(len(rows))),
        vehicle_sysids=tuple(k % CHUNK + 1 for k in range(len(rows))),
        initial_state=sc.initial_state[rows],
        formations={k: v[rows] for k, v in sc.formations.items()},
    )
    links = tuple(k // CHUNK for k in range(len(rows))) if len(rows) > CHUNK else ()
    argv = ["--target", url, *(["--pack"] if pack else [])]
    args = build_parser().parse_args([*argv, *(["--per-link", str(CHUNK)] if links else [])])
    target, listen, shared = endpoints_from_args(args)
    cfg = FleetConfig.from_scenario(sc, rates_hz={"LOCAL_POSITION_NED": 50.0}, links=links)
    engine = SitlEngine(cfg, SimClock(cfg.dt, speed=1.0))
    server = SitlServer(
        engine,
        target=target,
        listen=listen,
        shared=shared,
        pack_bytes=args.pack,
        **({} if reorder else {"rx_reorder": False}),
    )

    def first() -> None:
        print(_FIRST_LINE, getattr(server, "setpoints_first", 0), file=sys.stderr, flush=True)
        lost = server.stats().rejected["transport_dropped"]
        print(_DROPPED_LINE, lost, file=sys.stderr, flush=True)

    if profile is None:
        asyncio.run(serve(engine, server))
        first()
        return 0
    import cProfile

    prof = cProfile.Profile(time.process_time)
    prof.enable()
    try:
        asyncio.run(serve(engine, server))
    finally:
        prof.disable()
        prof.dump_stats(profile)
    first()
    return 0


_FIRST_LINE = "bench: setpoint datagrams taken first"
"""How a fleet worker reports, on stderr as it ends, the setpoint datagrams its server
took ahead of a receive backlog (``SitlServer.setpoints_first``; 0 on a tree without)."""


_DROPPED_LINE = "bench: datagrams the transport dropped"
"""The same for what the fleet's sockets lost (the inbox full, the rate limit, the kernel's
buffer overflowing: ``ServerStats.rejected["transport_dropped"]``)."""


def fleet_log_counts(log: str, procs: int) -> dict:
    """Failsafes, OFFBOARD refusals, setpoints taken first and transport drops in the fleet logs
    ``{log}-{c}.log`` (:func:`start_fleet`)."""
    text = "".join(Path(f"{log}-{c}.log").read_text() for c in range(procs))
    first = [int(m) for m in re.findall(rf"^{_FIRST_LINE} (\d+)$", text, flags=re.M)]
    lost = [int(m) for m in re.findall(rf"^{_DROPPED_LINE} (\d+)$", text, flags=re.M)]
    return {
        "failsafes": text.count("Failsafe: offboard signal lost"),
        "denied": text.count("Offboard denied"),
        "setpoints_first": sum(first) if first else None,
        "transport_dropped": sum(lost) if lost else None,
    }


def proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def fleet_cpu(procs) -> float:
    return sum(proc_cpu(p.pid) for p in procs)


_LPN_HEADER_TAIL = bytes((1, 32, 0, 0))
"""A LOCAL_POSITION_NED frame's header ends so (component 1, message id 32 in three
bytes): counted in the fleet's datagrams to tell the steps it ran."""
_ANSWER_TAILS = (bytes((1, 77, 0, 0)), bytes((1, 22, 0, 0)))
"""The same for COMMAND_ACK and PARAM_VALUE: the answers to the engage burst (``--feed``;
a payload holding those four bytes would count too, rarely)."""


def _setpoint_datagrams(enc, rows: int, stamp_ms: int, limit: int) -> list[bytes]:
    """The service's setpoints for vehicles 1..rows of one link (velocity 8 m/s north,
    altitude 60 m, as :func:`gcs.service.fleet_links.px4_setpoint_fields` lays them out),
    frames back to back, cut where a frame begins past a multiple of ``limit`` bytes
    (as :meth:`gcs.service.fleet_links.FleetLinks._send_packed` cuts them)."""
    from gcs.service.fleet_links import px4_setpoint_fields

    refs = np.zeros((rows, 3))
    refs[:, 1] = 8.0
    refs[:, 2] = 60.0
    idx = np.arange(rows)
    fields = px4_setpoint_fields(
        stamp_ms * 1e-3, idx + 1, refs, idx, np.zeros(rows), None, climb_rate=False
    )
    batch = enc.encode(fields, system=255, component=190, seq=idx & 0xFF)
    lens = batch.length.astype(np.int64)
    cols = np.arange(batch.data.shape[1])
    packed = batch.data[cols < lens[:, None]].tobytes()
    ends = np.cumsum(lens)
    starts = ends - lens
    cut = np.flatnonzero(np.diff(starts // limit, prepend=-1))
    bounds = np.r_[starts[cut], ends[-1]].tolist()
    return [packed[x:y] for x, y in itertools.pairwise(bounds)]


def _offboard_commands(rows: int) -> list[bytes]:
    """The engage burst for each of vehicles 1..rows: COMMAND_LONG DO_SET_MODE OFFBOARD and
    PARAM_REQUEST_READ COM_OF_LOSS_T (what the service sends every vehicle as it engages,
    :meth:`gcs.service.failsafe_params.FailsafeTimeouts.fetch`), one frame a datagram."""
    from protocol.codec import Encoder
    from protocol.enums import MavCmd, MavModeFlag
    from protocol.messages import CommandLong, ParamRequestRead
    from protocol.px4 import Px4Mode

    enc = Encoder(255, 190)
    main, sub = Px4Mode.OFFBOARD.value
    out = []
    for k in range(rows):
        out.append(
            enc.encode(
                CommandLong(
                    target_system=k + 1,
                    target_component=1,
                    command=int(MavCmd.DO_SET_MODE),
                    param1=float(MavModeFlag.CUSTOM_MODE_ENABLED),
                    param2=float(main),
                    param3=float(sub),
                )
            )
        )
        out.append(
            enc.encode(
                ParamRequestRead(
                    target_system=k + 1,
                    target_component=1,
                    param_id="COM_OF_LOSS_T",
                    param_index=-1,
                )
            )
        )
    return out


def _offboard_count(datagrams: list[bytes]) -> int:
    """Distinct (link, system) pairs whose newest HEARTBEAT in ``datagrams`` ((link,
    bytes) pairs) says OFFBOARD."""
    from protocol import framebatch as fb
    from protocol.px4 import Px4Mode, custom_mode

    if not datagrams:
        return 0
    buf, starts, ends = fb.pack([d for _, d in datagrams])
    w = fb.walk(buf, starts, ends)
    link = np.array([c for c, _ in datagrams])[w.dg]
    hb = np.flatnonzero(w.msgid == 0)
    mode = buf[w.start[hb, None] + 10 + np.arange(4)].astype(np.int64) @ (256 ** np.arange(4))
    newest: dict[tuple[int, int], int] = {}
    for lk, sid, m in zip(link[hb].tolist(), w.sysid[hb].tolist(), mode.tolist(), strict=True):
        newest[(lk, sid)] = m
    return sum(m == custom_mode(Px4Mode.OFFBOARD) for m in newest.values())


def fleet_only(
    n: int,
    seconds: float,
    base: int,
    pack: bool,
    warmup: float = 4.0,
    feed: bool = False,
    profile: str | None = None,
    log: str | None = None,
    reorder: bool = True,
) -> dict:
    """The fleet's own cost: ``n`` vehicles (``start_fleet``) streaming to ports this
    process binds and drains, their CPU time over ``seconds`` after ``warmup`` s from the
    moment every process streams, per 20 ms step and per 250 vehicles, and per step the
    fleet really ran (counted in its LOCAL_POSITION_NED frames).

    Without ``feed`` nothing is sent to the fleet (its sending side alone). With ``feed``
    this process plays the service's part on the wire: from the fleet's first datagram on
    it sends every vehicle a SET_POSITION_TARGET_LOCAL_NED every 20 ms, packed per link
    as the service packs them (:data:`gcs.service.fleet_links.PACK_BYTES`), and the engage
    burst (:func:`_offboard_commands`) 1 s into the warm-up; after the window
    it reads the HEARTBEATs of 1.5 s and reports how many vehicles fly OFFBOARD (all of
    them, if the setpoints were taken: PX4 leaves OFFBOARD when they stop). ``log``,
    ``reorder``: :func:`start_fleet`'s (with ``log``, :func:`fleet_log_counts` too)."""
    import select

    from gcs.service.fleet_links import PACK_BYTES
    from protocol.codec import BatchEncoder

    parts = chunks(n)
    socks = []
    for c in range(len(parts)):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", base + c))
        s.setblocking(False)
        socks.append(s)
    procs = start_fleet(n, base, pack, profile, log, reorder)
    got = [0, 0, 0]  # datagrams, bytes, LOCAL_POSITION_NED frames in the window
    peer: list[tuple | None] = [None] * len(parts)
    enc = BatchEncoder("SET_POSITION_TARGET_LOCAL_NED")
    sent = [0, 0]  # setpoint frames, datagrams sent in the window
    keep: list[tuple[int, bytes]] = []
    t_start = time.perf_counter()
    commands = [_offboard_commands(len(r)) for r in parts] if feed else []
    commanded = [False] * len(parts)
    answers = [0, 0, math.inf, 0.0]  # ACKs, PARAM_VALUEs, burst sent at, last answer at
    next_tick = [t_start]

    def tick(count: bool) -> None:
        now = time.perf_counter()
        if now < next_tick[0]:
            return
        next_tick[0] += DT * (1 + math.floor((now - next_tick[0]) / DT))
        stamp = int(1000 * (now - t_start)) & 0xFFFFFFFF
        for c, rows in enumerate(parts):
            if peer[c] is None:
                continue
            dgs = _setpoint_datagrams(enc, len(rows), stamp, PACK_BYTES)
            for d in dgs:
                with contextlib.suppress(OSError):
                    socks[c].sendto(d, peer[c])
            if count:
                sent[0] += len(rows)
                sent[1] += len(dgs)
            if not commanded[c] and now - t_start > 1.0:
                commanded[c] = True
                answers[2] = min(answers[2], now)
                for d in commands[c]:
                    with contextlib.suppress(OSError):
                        socks[c].sendto(d, peer[c])

    def drain(until: float, count: bool, store: bool = False) -> None:
        while (left := until - time.perf_counter()) > 0:
            wait = min(left, 0.05, max(0.0, next_tick[0] - time.perf_counter())) if feed else 0.05
            ready, _, _ = select.select(socks, [], [], min(left, wait))
            for c, s in enumerate(socks):
                if s not in ready:
                    continue
                with contextlib.suppress(BlockingIOError):
                    while True:
                        d, addr = s.recvfrom(65536)
                        peer[c] = addr
                        if count:
                            got[0] += 1
                            got[1] += len(d)
                            got[2] += d.count(_LPN_HEADER_TAIL)
                        if store:
                            keep.append((c, d))
                        if feed:
                            acks, values = (d.count(t) for t in _ANSWER_TAILS)
                            if acks or values:
                                answers[0] += acks
                                answers[1] += values
                                answers[3] = time.perf_counter()
            if feed:
                tick(count)

    try:
        # every process streaming first (start-up takes seconds on a loaded machine)
        up_by = time.perf_counter() + 120
        while None in peer and time.perf_counter() < up_by:
            drain(time.perf_counter() + 0.2, False)
        drain(time.perf_counter() + warmup, False)
        cpu0, w0 = fleet_cpu(procs), time.perf_counter()
        drain(w0 + seconds, True)
        cpu, wall = fleet_cpu(procs) - cpu0, time.perf_counter() - w0
        if feed:
            drain(time.perf_counter() + 3.0, False, store=True)
    finally:
        stop_fleet(procs)
        for s in socks:
            s.close()
    steps = wall / DT
    # the steps the fleet really ran (one LOCAL_POSITION_NED per vehicle and step): on a
    # loaded machine a starved fleet runs behind real time, and its CPU per wall step
    # understates what a step costs
    sim_steps = max(got[2] / n, 1.0)
    return {
        "n": n,
        "pack": pack,
        "feed": feed,
        "real_time": sim_steps / steps,
        "fleet_cpu_ms_per_sim_step": 1e3 * cpu / sim_steps,
        "fleet_cpu_ms_per_step": 1e3 * cpu / steps,
        "fleet_cpu_ms_per_step_per_250": 1e3 * cpu / steps / (n / CHUNK),
        "fleet_cores": cpu / wall,
        "datagrams_per_step": got[0] / steps,
        "bytes_per_datagram": got[1] / max(got[0], 1),
        "setpoints_per_step": sent[0] / steps,
        "setpoint_datagrams_per_step": sent[1] / steps,
        "offboard": _offboard_count(keep) if feed else None,
        # the engage burst's answers (every vehicle one COMMAND_ACK and one PARAM_VALUE)
        # and the wall ms from sending it to the last of them
        "acks": answers[0] if feed else None,
        "param_values": answers[1] if feed else None,
        "burst_answered_ms": 1e3 * (answers[3] - answers[2]) if feed and answers[0] else None,
        "fleet_processes": len(procs),
        "rx_reorder": reorder,
        **(fleet_log_counts(log, len(procs)) if log else {}),
        "load": os.getloadavg(),
    }


def stop_fleet(procs) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def ours(
    n: int,
    seconds: float,
    base: int,
    profile: str | None,
    pack: bool = True,
    sample: str | None = None,
    sample_ms: float = 0.5,
    trace: str | None = None,
    gc_between_ticks: bool | None = None,
) -> dict:
    sc = synthetic(n, "ring", duration=seconds, dt=DT)
    parts = chunks(n)
    sysids = tuple(k + 1 for rows in parts for k in range(len(rows)))
    urls = tuple(f"udpin://127.0.0.1:{base + c}" for c, rows in enumerate(parts) for _ in rows)
    sc = replace(sc, vehicle_sysids=sysids, vehicle_links=urls)
    procs = start_fleet(n, base, pack)
    # gc_between_ticks only when asked (a tree before session 16 has no such option)
    gc_opt = {} if gc_between_ticks is None else {"gc_between_ticks": gc_between_ticks}
    svc = FormationService(
        sc, ServiceOptions(telemetry_hz=50, connect_timeout=90, **gc_opt), WallClock()
    )
    # the timing-robust projection's own wall time per call (it still runs: the figures
    # are the full pipeline's; this only tells its share apart)
    robust = _Timed(controller_mod.project_robust)
    controller_mod.project_robust = robust
    # this process's CPU time from takeover on: the flight's cost per step slot, the
    # receive path and everything between ticks included (the connect phase apart)
    flight_cpu: list[float] = []
    fleet_flight: list[float] = []  # the fleet processes' CPU over the same window
    start_flight = svc.rec.start_flight

    import cProfile

    # the flight only (the connect phase is another load): CPU time, other load aside
    prof = cProfile.Profile(time.process_time) if profile else None
    sampler = _Sampler(1e-3 * sample_ms) if sample else None

    def started() -> None:
        flight_cpu[:] = [cpu_seconds(), time.perf_counter()]
        fleet_flight[:] = [fleet_cpu(procs)]
        start_flight()
        tick_cpu.on = rx_cpu.on = True
        if tracer is not None:
            tracer.on = True
        if prof is not None:
            prof.enable()
        if sampler is not None:
            sampler.start()

    # the control tick's CPU and the receive path's (each drained batch) in flight: what
    # the process spends outside the tick is the flight's CPU less the tick's
    tick_cpu = svc._tick = _CpuTimed(svc._tick)
    rx_cpu = svc._received = _CpuTimed(svc._received)
    # --trace: every tick's wall, CPU, run-queue wait, GC, faults, switch flag (a CSV)
    tracer = _Tracer(svc._tick, svc, rx_cpu, robust) if trace else None
    if tracer is not None:
        svc._tick = tracer
    svc.rec.start_flight = started
    hold_all = svc.hold_all

    async def holding(timeout: float = 1.5) -> None:
        if len(flight_cpu) == 2:  # the flight ends here (the HOLD after it not counted)
            tick_cpu.on = rx_cpu.on = False
            if tracer is not None:
                tracer.on = False
            if prof is not None:
                prof.disable()
                prof.dump_stats(profile)
            if sampler is not None:
                sampler.stop()
            flight_cpu[:] = [cpu_seconds() - flight_cpu[0], time.perf_counter() - flight_cpu[1]]
            if sampler is not None:
                sampler.report(sample, flight_cpu[1] / DT)
            fleet_flight[:] = [fleet_cpu(procs) - fleet_flight[0]]
        await hold_all(timeout)

    svc.hold_all = holding
    try:
        cpu0 = cpu_seconds()
        wall0 = time.perf_counter()
        res = asyncio.run(svc.run())
        cpu = cpu_seconds() - cpu0
        wall = time.perf_counter() - wall0
    finally:
        controller_mod.project_robust = robust.fn
        stop_fleet(procs)
        if tracer is not None:  # also when the fleet never engaged (no flight to trace)
            print(
                f"{n:>5}   trace: before takeover {tracer.gc_before} collector passes by "
                f"generation, the longest {tracer.gc_before_max_ms:.0f} ms",
                flush=True,
            )
    ex = res.extra
    traced = tracer.report(trace, svc.rec.tick_seconds) if tracer is not None else None
    took = np.array(svc.rec.tick_seconds)
    rob = np.array(robust.calls[-took.size :]) if took.size else np.zeros(0)
    rest = took - rob if rob.size == took.size and took.size else None
    flown = max(res.record_times[-1] if res.record_times.size else 0.0, 1e-9)
    samples = sum(lk["position_samples"] for lk in ex["links"]) / n
    return {
        "n": n,
        "links": len(parts),
        "ticks": ex["control_ticks"],
        "skipped": ex["skipped_ticks"],
        "tick_p50_ms": 1e3 * (ex["tick_latency_p50_s"] or 0),
        "tick_p99_ms": 1e3 * (ex["tick_latency_p99_s"] or 0),
        # rx_lost: the endpoints' queue drops (the inbox's, counted there too) + overflow
        "rx_dropped": ex["rx_lost"],
        "samples_hz": samples / wall,  # connect phase included: reads low
        "flown_s": flown,
        "cpu": cpu / wall,
        # CPU ms of this process per 20 ms step slot from takeover to the end of the
        # flight (ticks, receive, send, everything; the HOLD after it not counted)
        "flight_cpu_ms_per_step": 1e3 * flight_cpu[0] / (flight_cpu[1] / DT)
        if flight_cpu
        else None,
        "flight_cpu": flight_cpu[0] / flight_cpu[1] if flight_cpu else None,
        "pack": pack,
        # of that: the control ticks' CPU (per step slot, skipped ones included), the rest
        # (receive, the loop, the periodic tasks), and the receive path alone
        "tick_cpu_ms_per_step": 1e3 * tick_cpu.cpu / (flight_cpu[1] / DT) if flight_cpu else None,
        "outside_tick_cpu_ms_per_step": 1e3 * (flight_cpu[0] - tick_cpu.cpu) / (flight_cpu[1] / DT)
        if flight_cpu
        else None,
        "rx_cpu_ms_per_step": 1e3 * rx_cpu.cpu / (flight_cpu[1] / DT) if flight_cpu else None,
        "rx_batches_per_step": rx_cpu.calls / (flight_cpu[1] / DT) if flight_cpu else None,
        "rx_datagrams_per_batch": rx_cpu.items / max(rx_cpu.calls, 1),
        # the fleet processes' CPU ms per 20 ms step in the same window (all of them)
        "fleet_cpu_ms_per_step": 1e3 * fleet_flight[0] / (flight_cpu[1] / DT)
        if flight_cpu and fleet_flight
        else None,
        "formation_m": res.summary()["formation_error_m"],
        "telemetry_rejected": ex["telemetry_rejected"],
        "robust_p50_ms": float(1e3 * np.percentile(rob, 50)) if rob.size else None,
        "robust_p99_ms": float(1e3 * np.percentile(rob, 99)) if rob.size else None,
        "tick_wo_robust_p50_ms": float(1e3 * np.percentile(rest, 50)) if rest is not None else None,
        "tick_wo_robust_p99_ms": float(1e3 * np.percentile(rest, 99)) if rest is not None else None,
        "robust_fallbacks": ex["timing_robust_fallbacks"],
        "setpoints_guarded": res.summary().get("setpoints_guarded"),
        "rx_batched": ex["rx_batched"],
        "rx_per_frame": ex["rx_per_frame"],
        "topology_switches": ex["topology_switches"],
        # the collector's passes the service ran between ticks (a tree before session 16:
        # none, CPython's automatic passes)
        "gc_between_ticks": getattr(svc.opt, "gc_between_ticks", None),
        "gc_passes_between_ticks": list(svc.gc.passes) if hasattr(svc, "gc") else None,
        **({"trace": traced} if traced is not None else {}),
    }


# ------------------------------------------------------------------ the pymavlink baseline

_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)


async def _baseline_loop(n: int, seconds: float, base: int) -> dict:
    from pymavlink.dialects.v20 import common as mavlink

    loop = asyncio.get_running_loop()
    parts = chunks(n)
    state = np.zeros((n, 6))
    heard = np.zeros(n, dtype=bool)
    samples = np.zeros(n, dtype=np.int64)
    addr_of: list[tuple | None] = [None] * n
    socks = []
    overflow = [0] * len(parts)
    parsers = []
    for c, rows in enumerate(parts):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        s.bind(("127.0.0.1", base + c))
        s.setblocking(False)
        socks.append(s)
        parsers.append(mavlink.MAVLink(None, 255, 190))
        first = rows.start

        def readable(s=s, c=c, first=first, last=rows.stop, mav=parsers[-1]) -> None:
            for _ in range(1024):
                try:
                    data, anc, _f, addr = s.recvmsg(65536, socket.CMSG_SPACE(4))
                except (BlockingIOError, InterruptedError):
                    return
                for level, kind, cdata in anc:
                    if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL:
                        overflow[c] = struct.unpack("I", cdata[:4])[0]
                try:
                    msgs = mav.parse_buffer(data)
                except Exception:  # a bad frame: pymavlink raises; count nothing, go on
                    continue
                for m in msgs or ():
                    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                        i = first + m.get_srcSystem() - 1
                        if first <= i < last:
                            state[i] = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
                            heard[i] = True
                            samples[i] += 1
                            addr_of[i] = addr

        loop.add_reader(s.fileno(), readable)
    encoders = [mavlink.MAVLink(None, 255, 190) for _ in parts]
    chunk_of = np.concatenate([np.full(len(r), c) for c, r in enumerate(parts)])
    # wait for the fleet (bounded), then measure `seconds` of 50 Hz ticks
    deadline = loop.time() + 60
    while not heard.all() and loop.time() < deadline:  # noqa: ASYNC110 (a poll, bounded)
        await asyncio.sleep(0.05)
    samples[:] = 0
    ticks = skipped = 0
    took = []
    cpu0 = cpu_seconds()
    wall0 = time.perf_counter()
    nxt = loop.time()
    end = nxt + seconds
    while nxt < end:
        w0 = time.perf_counter()
        stamp = int(loop.time() * 1000) & 0xFFFFFFFF
        for i in range(n):
            a = addr_of[i]
            if a is None:
                continue
            c = chunk_of[i]
            x = state[i]
            frame = (
                encoders[c]
                .set_position_target_local_ned_encode(
                    stamp,
                    i - parts[c].start + 1,
                    1,
                    1,
                    0xDE3,
                    0.0,
                    0.0,
                    float(x[2]),
                    float(x[3]),
                    float(x[4]),
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                )
                .pack(encoders[c])
            )
            with contextlib.suppress(OSError):
                socks[c].sendto(frame, a)
        took.append(time.perf_counter() - w0)
        ticks += 1
        nxt += DT
        late = loop.time() - nxt
        if late > 0:
            miss = math.floor(late / DT) + 1
            skipped += miss
            nxt += miss * DT
        await asyncio.sleep(max(0.0, nxt - loop.time()))
    wall = time.perf_counter() - wall0
    cpu = cpu_seconds() - cpu0
    for s in socks:
        loop.remove_reader(s.fileno())
        s.close()
    t = np.array(took) * 1e3
    return {
        "ticks": ticks,
        "skipped": skipped,
        "tick_p50_ms": float(np.percentile(t, 50)),
        "tick_p99_ms": float(np.percentile(t, 99)),
        "rx_dropped": int(sum(overflow)),
        "samples_hz": float(samples.sum() / n / wall),
        "cpu": cpu / wall,
        "heard": int(heard.sum()),
    }


def baseline(n: int, seconds: float, base: int, pack: bool = True) -> dict:
    procs = start_fleet(n, base, pack)
    try:
        return asyncio.run(_baseline_loop(n, seconds, base))
    finally:
        stop_fleet(procs)


def main() -> int:
    if sys.argv[1:2] == ["--fleet-worker"]:
        n, start, stop, url, pack = sys.argv[2:7]
        rest = sys.argv[7:]
        prof = next((a for a in rest if not a.startswith("--")), None)
        reorder = "--no-rx-reorder" not in rest
        return fleet_worker(int(n), int(start), int(stop), url, pack == "pack", prof, reorder)
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 600, 1000])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument(
        "--base-port",
        type=int,
        default=None,
        help="the first of the UDP ports used (ours from it, the baseline's from it + 50); "
        "default: a block of 100 free ones below the ephemeral range (tests/ports.py)",
    )
    ap.add_argument("--json", metavar="FILE", help="write the figures as a JSON list")
    ap.add_argument("--no-baseline", action="store_true", help="measure ours only")
    ap.add_argument("--profile", metavar="PREFIX", help="cProfile ours in flight to PREFIX-N.prof")
    ap.add_argument(
        "--sample",
        metavar="PREFIX",
        help="a sampling CPU profile of ours in flight to PREFIX-N.txt (SIGPROF)",
    )
    ap.add_argument("--sample-ms", type=float, default=0.5, help="--sample's interval, CPU ms")
    ap.add_argument(
        "--gc-between-ticks",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="ServiceOptions.gc_between_ticks (the collector's passes between ticks; "
        "default: the service's own default)",
    )
    ap.add_argument(
        "--trace",
        metavar="PREFIX",
        help="every tick of ours in flight to PREFIX-N.csv: wall, thread CPU, run-queue "
        "wait, GC, page faults, context switches, topology-switch flag, receive between",
    )
    ap.add_argument(
        "--pack",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the fleet processes pack each step's frames into datagrams of up to 1400 "
        "bytes (vehicle_sim --pack; default on; --no-pack: one datagram per vehicle)",
    )
    ap.add_argument(
        "--fleet-only",
        action="store_true",
        help="measure the fleet processes only (streaming to sockets this process drains, "
        "no service): their CPU per step, with and without --pack",
    )
    ap.add_argument(
        "--feed",
        action="store_true",
        help="with --fleet-only: send the fleet the service's traffic (every vehicle a "
        "packed SET_POSITION_TARGET_LOCAL_NED every 20 ms, one DO_SET_MODE OFFBOARD and one "
        "PARAM_REQUEST_READ), packed fleet only",
    )
    ap.add_argument(
        "--fleet-profile",
        metavar="PREFIX",
        help="with --fleet-only: cProfile (CPU time) each fleet process to PREFIX-N-pack-C.prof",
    )
    ap.add_argument(
        "--fleet-log",
        metavar="PREFIX",
        help="with --fleet-only: keep each fleet process's log in PREFIX-N-C.log and count "
        "its failsafes, OFFBOARD refusals and setpoints taken ahead of a backlog",
    )
    ap.add_argument(
        "--no-rx-reorder",
        action="store_true",
        help="with --fleet-only: the fleet takes its setpoints in wire order behind a "
        "receive backlog (SitlServer(rx_reorder=False), as before session 15)",
    )
    ap.add_argument(
        "--fleet-layout",
        choices=("auto", "processes", "one"),
        default="auto",
        help="processes: one vehicle_sim per link of 250 vehicles; one: one process serving "
        "every link (vehicle_sim --per-link 250); auto (default): one (with the service "
        "too since it takes the engage burst batched; before, one process lost OFFBOARD "
        "at 1000 vehicles in most runs here; docs/benchmarks.md)",
    )
    ap.add_argument(
        "--fleet-processes",
        action="store_true",
        help="the same as --fleet-layout processes",
    )
    args = ap.parse_args()
    if args.base_port is None:
        args.base_port = free_port_block(100)
    layout = "processes" if args.fleet_processes else args.fleet_layout
    if layout == "auto":
        layout = "one"
    LAYOUT["fleet_processes"] = layout == "processes"
    if args.fleet_only:
        print(
            f"{'N':>5} {'pack':>5} {'feed':>5} {'fleet CPU ms/step':>17} {'per sim step':>12} "
            f"{'real time':>9} {'per 250':>8} "
            f"{'cores':>6} {'datagrams/step':>14} {'bytes/dgram':>11} {'setpoints/step':>14} "
            f"{'offboard':>8} {'acks':>5} {'params':>6} {'answered ms':>11} {'load':>5}",
            flush=True,
        )
        out = []
        for n in args.sizes:
            for pack in (True,) if args.feed else (False, True):
                prof = args.fleet_profile
                r = fleet_only(
                    n,
                    args.seconds,
                    args.base_port,
                    pack,
                    feed=args.feed,
                    profile=f"{prof}-{n}-{'pack' if pack else 'nopack'}" if prof else None,
                    log=f"{args.fleet_log}-{n}" if args.fleet_log else None,
                    reorder=not args.no_rx_reorder,
                )
                out.append(r)
                print(
                    f"{n:>5} {'yes' if pack else 'no':>5} {'yes' if r['feed'] else 'no':>5} "
                    f"{r['fleet_cpu_ms_per_step']:>17.2f} {r['fleet_cpu_ms_per_sim_step']:>12.2f} "
                    f"{r['real_time']:>9.2f} "
                    f"{r['fleet_cpu_ms_per_step_per_250']:>8.2f} {r['fleet_cores']:>6.2f} "
                    f"{r['datagrams_per_step']:>14.1f} {r['bytes_per_datagram']:>11.0f} "
                    f"{r['setpoints_per_step']:>14.1f} "
                    f"{r['offboard'] if r['offboard'] is not None else '':>8} "
                    f"{r['acks'] if r['acks'] is not None else '':>5} "
                    f"{r['param_values'] if r['param_values'] is not None else '':>6} "
                    f"{r['burst_answered_ms'] or 0:>11.0f} "
                    f"{r['load'][0]:>5.2f}",
                    flush=True,
                )
                if "failsafes" in r:
                    print(
                        f"      fleet log: {r['failsafes']} failsafes, {r['denied']} OFFBOARD "
                        f"denied, {r['setpoints_first']} setpoint datagrams taken first "
                        f"(rx_reorder {'on' if r['rx_reorder'] else 'off'}), "
                        f"{r['transport_dropped']} dropped by the transport",
                        flush=True,
                    )
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        return 0
    print(
        f"{'N':>5} {'who':>9} {'ticks':>6} {'skipped':>8} {'p50 ms':>7} {'p99 ms':>7} "
        f"{'rx dropped':>10} {'samples/s/veh':>13} {'CPU':>5}",
        flush=True,
    )
    out = []
    for n in args.sizes:
        try:
            r = ours(
                n,
                args.seconds,
                args.base_port,
                f"{args.profile}-{n}.prof" if args.profile else None,
                args.pack,
                f"{args.sample}-{n}.txt" if args.sample else None,
                args.sample_ms,
                f"{args.trace}-{n}.csv" if args.trace else None,
                args.gc_between_ticks,
            )
        except LinkTimeoutError as err:  # the fleet never came up (e.g. a loaded machine)
            # the vehicle lists counted, so the reason is not cut off behind them
            why = re.sub(r"\[[^\]]*\]", lambda m: f"[{m[0].count(',') + 1} vehicles]", str(err))
            print(f"{n:>5}      ours failed: {why[:300]}", flush=True)
            out.append({"n": n, "error": why[:1000], "load": os.getloadavg()})
            continue
        rows = [("ours", r)]
        if not args.no_baseline:
            r["baseline_pymavlink"] = baseline(n, args.seconds, args.base_port + 50, args.pack)
            rows.append(("pymavlink", r["baseline_pymavlink"]))
        r["load"] = os.getloadavg()
        if r["robust_p50_ms"] is not None:
            print(
                f"{n:>5}   robust projection p50 {r['robust_p50_ms']:.2f} p99 "
                f"{r['robust_p99_ms']:.2f} ms; the rest of the tick p50 "
                f"{r['tick_wo_robust_p50_ms']:.2f} p99 {r['tick_wo_robust_p99_ms']:.2f} ms; "
                f"datagrams batched {r['rx_batched']}, per frame {r['rx_per_frame']}; "
                f"in flight {r['flight_cpu_ms_per_step']:.2f} CPU ms per 20 ms step "
                f"({100 * r['flight_cpu']:.0f} % of a core: ticks "
                f"{r['tick_cpu_ms_per_step']:.2f}, outside them "
                f"{r['outside_tick_cpu_ms_per_step']:.2f}, of which receive "
                f"{r['rx_cpu_ms_per_step']:.2f} in {r['rx_batches_per_step']:.1f} batches of "
                f"{r['rx_datagrams_per_batch']:.1f} datagrams); the fleet "
                f"{r['fleet_cpu_ms_per_step']:.2f} CPU ms per step "
                f"({'packed' if r['pack'] else 'unpacked'})",
                flush=True,
            )
        if r.get("trace"):
            tr = r["trace"]
            print(
                f"{n:>5}   trace: wall p50/p99 {tr['wall_p50_p99'][0]:.2f}/"
                f"{tr['wall_p50_p99'][1]:.2f} ms, thread CPU {tr['cpu_p50_p99'][0]:.2f}/"
                f"{tr['cpu_p50_p99'][1]:.2f}, off CPU {tr['off_cpu_p50_p99'][0]:.2f}/"
                f"{tr['off_cpu_p50_p99'][1]:.2f}; run queue {tr['runq_ms_total']:.1f} ms in "
                f"{tr['ticks_preempted']} preempted ticks; GC in {tr['gc_ticks']} ticks "
                f"({tr['gc_ms_total']:.1f} ms), passes by generation "
                f"{tr['gc_passes_by_generation']}; {tr['switch_ticks']} switch ticks; "
                f"before takeover {tr['gc_before_takeover']} passes, the longest "
                f"{tr['gc_before_takeover_max_ms']:.0f} ms",
                flush=True,
            )
        for who, x in rows:
            print(
                f"{n:>5} {who:>9} {x['ticks']:>6} {x['skipped']:>8} {x['tick_p50_ms']:>7.2f} "
                f"{x['tick_p99_ms']:>7.2f} {x['rx_dropped']:>10} {x['samples_hz']:>13.1f} "
                f"{100 * x['cpu']:>4.0f}%",
                flush=True,
            )
        out.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
