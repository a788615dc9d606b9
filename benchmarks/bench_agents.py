"""N formation agents on this machine: CPU per agent, broker messages/s, state latency.

    .venv/bin/python benchmarks/bench_agents.py --sizes 10 50 100 --seconds 20 --json agents.json

For each fleet size N: a synthetic ring fleet of N vehicles (:func:`gcs.mission.synthetic.
synthetic`, the paper's gains, limits and delay classes; every vehicle hears 1-2 ring
neighbours, as in the paper's six) at the control period ``--dt`` (default 0.05 s),
simulated by one ``vehicle_sim`` process over UDP (vehicle k to port base + k − 1), a
private Mosquitto on loopback (``sys_interval 1``), and N real :class:`gcs.agent.agent.
FormationAgent` s — the code of ``gcs agent``: MAVLink link, MQTT session, the law —
hosted ``--per-worker`` to a process (one asyncio loop each; N processes of a full Python
each would measure the interpreter, not the agent).

The whole run goes at ``--speed X`` (sim seconds per wall second; ``auto``: what the
machine can carry, ``min(1, cores / (N · 5 ms · rate))`` from a first guess of 5 ms of
CPU per tick, which the run then measures). Reported per size (``--json``: one object per
size):

* ``speed`` and ``tick_hz_wall``: control ticks per agent per wall second achieved
  (``rate × speed`` if nobody fell behind; ``overruns`` counts skipped ticks);
* ``cpu_ms_per_tick``: CPU of the agent processes per agent tick (everything: MAVLink
  decode, MQTT in and out, the law, the setpoint encode), and ``cores_per_agent_at_rate``
  (column ``cpu/sim_s``): CPU seconds per agent per simulated second, which is the cores
  one agent needs at the mission's rate 1/Δt in real time and sizes hosts;
* ``cpu_cores_used`` / ``sim_cores`` / ``broker_cores`` / ``total_cores``: cores (CPU s
  per wall s over the window) of the agent processes, the ``vehicle_sim`` and Mosquitto
  (their /proc counters), and their sum: what the whole fleet took of the machine;
* ``broker_in_per_s`` / ``broker_out_per_s``: PUBLISH messages the broker received and sent
  per wall second (its ``$SYS/broker/publish/messages/{received,sent}``), and
  ``per_agent_in_hz`` / ``per_agent_out_hz`` the same per agent per tick rate (what a
  fleet of 10,000 scales by, docs/scaling.md);
* ``latency_ms``: end-to-end state latency per edge, the agents' own measurement
  (arrival − the state's stamp, which includes the vehicle's telemetry age and the
  broker), p50 / p99 over edges of each edge's mean, and the worst edge's max, in
  simulated ms (what the law sees; since the start, so the worst max includes start-up);
* ``loop_stall_s_per_s``: wall seconds per second the agents' event loops woke a 10 ms
  timer more than 50 ms late (summed over workers): every agent of a worker ticks on the
  same step grid and the simulator steps every vehicle at once, so a worker's work comes
  in bursts; a burst longer than Δt/speed skips ticks (``overruns``);
* ``engaging_after_s`` / ``flying_after_s``: wall seconds from launch until every agent
  had its vehicle (status ``engaging``) and until every agent had taken the start.

``BENCH_AGENTS_PROFILE=PREFIX`` writes a cProfile (CPU time) of each worker's measured
window to PREFIX.<pid>.

Figures are only relative on a shared machine: the 1-minute load is printed with them.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
GUESS_MS = 5.0


def free_port_block(count: int) -> int:
    """A block of ``count`` free UDP ports and one TCP port after them, below the
    kernel's ephemeral range (``ip_local_port_range``): a block taken from that range
    (a port 0 bind) is where the simulator's and the agents' own sockets get their
    ephemeral ports, and an agent's bind then failed with EADDRINUSE at N = 100."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    rng = random.Random(os.getpid())
    for _ in range(200):
        base = rng.randrange(10000, max(10001, low - count - 1))
        socks = []
        try:
            for k in range(count):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", base + k))
            t = socket.socket()
            socks.append(t)
            t.bind(("127.0.0.1", base + count))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free port block")


# -- the worker: agents in one loop --------------------------------------------------------
async def _worker(spec: dict) -> dict:
    from gcs.agent.agent import AgentOptions, FormationAgent, agent_clock
    from gcs.agent.payload import mission_tag
    from gcs.mission.compile import load_mission_text
    from gcs.service.mqtt import MqttSettings

    text = spec["text"]
    sc = load_mission_text(text, spec["mission"])
    settings = MqttSettings.from_url(f"mqtt://127.0.0.1:{spec['broker']}", spec["fleet"])
    clock, unix = agent_clock(spec["speed"])
    agents = []
    for k in spec["vehicles"]:
        opt = AgentOptions(
            vehicle=k,
            mqtt=settings,
            mavlink=f"udpin://127.0.0.1:{spec['base'] + k - 1}",
            duration=math.inf,
            connect_timeout=120.0,
            # statuses every 2 s of mission: a 100-agent fleet at speed 0.05 would
            # otherwise wait 20 s of wall for one
            status_every=min(1.0, 2.0 * spec["speed"]),
        )
        agents.append(FormationAgent(sc, opt, clock, unix, tag=mission_tag(text)))
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    cpu0 = None
    ticks0: dict[int, int] = {}
    stalls: list[float] = []

    async def watch_loop() -> None:
        """The event loop's own lateness: a 10 ms wall sleep's overshoot, kept when it
        exceeds 50 ms (a loop that cannot wake its tasks on time skips their ticks)."""
        while True:
            a = time.monotonic()
            await asyncio.sleep(0.01)
            late = time.monotonic() - a - 0.01
            if late > 0.05:
                stalls.append(late)

    async with asyncio.TaskGroup() as tg:
        for a in agents:
            tg.create_task(a.run(), name=f"agent{a.opt.vehicle}")
        watcher = tg.create_task(watch_loop(), name="watch-loop")
        # the measured window starts when the parent says (SIGUSR1: every agent flies)
        mark = asyncio.Event()
        loop.add_signal_handler(signal.SIGUSR1, mark.set)
        await asyncio.wait(
            [asyncio.ensure_future(mark.wait()), asyncio.ensure_future(stop.wait())],
            return_when=asyncio.FIRST_COMPLETED,
        )
        if not mark.is_set():  # stopped before the window: no figures
            for a in agents:
                a.request_stop()
            watcher.cancel()
            return {}
        cpu0 = _cpu()
        wall0 = time.monotonic()
        ticks0 = {a.opt.vehicle: a.ticks for a in agents}
        stalls.clear()
        over0 = sum(a.overruns for a in agents)
        await stop.wait()
        cpu1, wall1 = _cpu(), time.monotonic()
        out = {
            "agents": len(agents),
            "cpu_s": cpu1 - cpu0,
            "wall_s": wall1 - wall0,
            "ticks": sum(a.ticks - ticks0[a.opt.vehicle] for a in agents),
            "overruns": sum(a.overruns for a in agents) - over0,
            "modes": [a.mode for a in agents],
            "edges": [e for a in agents for e in a.status()["edges"]],
            "loop_stalls": len(stalls),
            "loop_stall_max_s": max(stalls, default=0.0),
            "loop_stall_total_s": sum(stalls),
        }
        # written before the agents stop (their HOLD and exit are not measured)
        for prof in _PROFILE:
            prof.disable()
            prof.dump_stats(f"{os.environ['BENCH_AGENTS_PROFILE']}.{os.getpid()}")
        await asyncio.to_thread(Path(spec["out"]).write_text, json.dumps(out))
        for a in agents:
            a.request_stop()
        watcher.cancel()
    return out


_PROFILE: list = []
"""[a cProfile.Profile] of the worker (``BENCH_AGENTS_PROFILE=PREFIX``: dumped to
PREFIX.<pid> when the measured window ends)."""


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def worker_main(path: str) -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    if os.environ.get("BENCH_AGENTS_DEBUG"):  # asyncio's slow-callback warnings
        logging.getLogger("asyncio").setLevel(logging.WARNING)
    spec = json.loads(Path(path).read_text())
    spec["text"] = Path(spec["mission"]).read_text()
    prof = os.environ.get("BENCH_AGENTS_PROFILE")
    if not prof:
        asyncio.run(_worker(spec))
        return 0
    import cProfile

    _PROFILE.append(cProfile.Profile(time.process_time))
    _PROFILE[0].enable()
    asyncio.run(_worker(spec), debug=bool(os.environ.get("BENCH_AGENTS_DEBUG")))
    return 0


# -- the parent ---------------------------------------------------------------------------
class Sys:
    """The broker's $SYS counters (a thread-free aiomqtt client in its own loop)."""

    TOPICS = ("$SYS/broker/publish/messages/received", "$SYS/broker/publish/messages/sent")

    @staticmethod
    async def read(port: int, wait: float = 3.0) -> dict[str, int]:
        import aiomqtt

        got: dict[str, int] = {}
        async with aiomqtt.Client("127.0.0.1", port, identifier=f"sys-{os.getpid()}") as c:
            for t in Sys.TOPICS:
                await c.subscribe(t)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait):
                    async for m in c.messages:
                        got[str(m.topic)] = int(bytes(m.payload))
                        if len(got) == len(Sys.TOPICS):
                            break
        return got


async def statuses(port: int, fleet: str, n: int, wait: float) -> dict[int, dict]:
    import aiomqtt

    out: dict[int, dict] = {}
    async with aiomqtt.Client("127.0.0.1", port, identifier=f"st-{os.getpid()}") as c:
        await c.subscribe(f"formation/{fleet}/agents/+/status")
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait):
                async for m in c.messages:
                    if m.payload:
                        out[int(str(m.topic).split("/")[3])] = json.loads(bytes(m.payload))
                    if len(out) == n and all(s.get("mode") for s in out.values()):
                        break
    return out


async def publish_start(port: int, fleet: str, t0: float, tag: int) -> None:
    import aiomqtt

    async with aiomqtt.Client("127.0.0.1", port) as c:
        body = json.dumps({"t0_unix": t0, "mission_tag": f"{tag:08x}"})
        await c.publish(f"formation/{fleet}/agents/start", body, qos=1, retain=True)


_TOLD: dict = {}


def _progress(n: int, launched: float, st: dict[int, dict]) -> None:
    """One line on stderr when the agents' modes change (how the start-up goes)."""
    modes: dict[str, int] = {}
    for v in st.values():
        modes[v.get("mode", "?")] = modes.get(v.get("mode", "?"), 0) + 1
    told = ", ".join(f"{k} {c}" for k, c in sorted(modes.items()))
    if _TOLD.get(n) == (len(st), told):
        time.sleep(0.5)  # retained statuses come at once: poll, do not spin
        return
    _TOLD[n] = (len(st), told)
    print(
        f"  N={n} +{time.monotonic() - launched:.0f} s: {len(st)} statuses ({told})",
        file=sys.stderr,
        flush=True,
    )


def run_size(n: int, args, tmp: Path) -> dict:
    from gcs.agent.agent import SCALED_EPOCH
    from gcs.agent.payload import mission_tag
    from gcs.mission.synthetic import synthetic, to_mission_yaml

    rate = 1.0 / args.dt
    if args.speed == "auto":
        speed = min(1.0, args.cores * 1000.0 / (n * GUESS_MS * rate))
    else:
        speed = float(args.speed)
    sc = synthetic(n, "ring", duration=300.0, dt=args.dt)
    text = to_mission_yaml(sc)
    mission = tmp / f"ring{n}.yaml"
    mission.write_text(text)
    base = free_port_block(n)
    port = base + n
    conf = tmp / "mosquitto.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nsys_interval 1\n"
        "max_queued_messages 10000\nlog_type error\n"
    )
    fleet = f"bench{n}"
    procs: list[subprocess.Popen] = []
    logs = open(tmp / f"logs{n}.txt", "ab")  # noqa: SIM115
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start(cmd):
        p = subprocess.Popen(cmd, env=env, stdout=logs, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    launched = time.monotonic()
    try:
        broker = start([MOSQUITTO, "-c", str(conf)])
        time.sleep(0.5)
        sim = start(
            [sys.executable, "-m", "vehicle_sim", "--mission", str(mission), "--target",
             f"127.0.0.1:{base}", "--speed", str(speed), "--log-level", "WARNING"]
        )  # fmt: skip
        workers = []
        ids = list(sc.vehicle_ids)
        for w, i in enumerate(range(0, n, args.per_worker)):
            spec = {
                "mission": str(mission),
                "broker": port,
                "fleet": fleet,
                "speed": speed,
                "base": base,
                "vehicles": ids[i : i + args.per_worker],
                "out": str(tmp / f"w{n}-{w}.json"),
            }
            sp = tmp / f"w{n}-{w}.spec.json"
            sp.write_text(json.dumps(spec))
            workers.append((start([sys.executable, __file__, "--worker", str(sp)]), spec))
        # every agent engaging, then mission time 0 two mission seconds ahead
        deadline = time.monotonic() + args.startup
        st: dict[int, dict] = {}
        while time.monotonic() < deadline:
            st = asyncio.run(statuses(port, fleet, n, 5.0))
            _progress(n, launched, st)
            if len(st) == n and all(s.get("mode") == "engaging" for s in st.values()):
                engaging_s = time.monotonic() - launched
                break
        else:
            tail = (tmp / f"logs{n}.txt").read_text(errors="replace")[-3000:]
            raise RuntimeError(f"N={n}: agents not engaging: {sorted(st)[:5]}...\n{tail}")
        vnow = SCALED_EPOCH + (time.time() - SCALED_EPOCH) * speed
        asyncio.run(publish_start(port, fleet, vnow + 2.0, mission_tag(text)))
        deadline = time.monotonic() + args.startup
        while time.monotonic() < deadline:
            st = asyncio.run(statuses(port, fleet, n, 5.0))
            _progress(n, launched, st)
            # took the start: flying the law, or holding for a starved neighbour
            if len(st) == n and all(s.get("mode") in ("flying", "holding") for s in st.values()):
                break
        flying = sum(s.get("mode") == "flying" for s in st.values())
        started_s = time.monotonic() - launched
        for p, _ in workers:
            p.send_signal(signal.SIGUSR1)
        s0, t0 = asyncio.run(Sys.read(port)), time.monotonic()
        others0 = _proc_cpu(broker.pid), _proc_cpu(sim.pid)
        time.sleep(args.seconds)
        others1 = _proc_cpu(broker.pid), _proc_cpu(sim.pid)
        s1, t1 = asyncio.run(Sys.read(port)), time.monotonic()
        load = os.getloadavg()[0]
        for p, _ in workers:
            p.send_signal(signal.SIGTERM)
        results = []
        for p, spec in workers:
            out = Path(spec["out"])
            deadline = time.monotonic() + 60
            while not out.exists() and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            if not out.exists():
                tail = (tmp / f"logs{n}.txt").read_text(errors="replace")[-3000:]
                raise RuntimeError(f"N={n}: a worker gave no figures\n{tail}")
            time.sleep(0.2)  # the file is written in one call; let it finish
            results.append(json.loads(out.read_text()))
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        logs.close()
    window = t1 - t0
    rx = (s1[Sys.TOPICS[0]] - s0[Sys.TOPICS[0]]) / window
    tx = (s1[Sys.TOPICS[1]] - s0[Sys.TOPICS[1]]) / window
    cpu = sum(r["cpu_s"] for r in results)
    ticks = sum(r["ticks"] for r in results)
    wall = max(r["wall_s"] for r in results)
    edges = [e for r in results for e in r["edges"] if e["count"]]
    means = sorted(e["mean_s"] * 1000 for e in edges)
    broker_cores = (others1[0] - others0[0]) / window
    sim_cores = (others1[1] - others0[1]) / window
    tick_hz = ticks / n / wall
    q = lambda xs, p: xs[min(len(xs) - 1, int(p * len(xs)))] if xs else math.nan  # noqa: E731
    return {
        "agents": n,
        "flying": flying,
        "per_worker": args.per_worker,
        "dt": args.dt,
        "speed": round(speed, 4),
        "tick_hz_wall": round(tick_hz, 2),
        "overruns": sum(r["overruns"] for r in results),
        "cpu_ms_per_tick": round(1000 * cpu / ticks, 2) if ticks else math.nan,
        "cores_per_agent_at_rate": round(cpu / ticks * rate, 3) if ticks else math.nan,
        "cpu_cores_used": round(cpu / wall, 2),
        "sim_cores": round(sim_cores, 3),
        "broker_cores": round(broker_cores, 3),
        "total_cores": round(cpu / wall + sim_cores + broker_cores, 2),
        "loop_stall_s_per_s": round(sum(r["loop_stall_total_s"] for r in results) / wall, 3),
        "engaging_after_s": round(engaging_s, 1),
        "flying_after_s": round(started_s, 1),
        "broker_in_per_s": round(rx, 1),
        "broker_out_per_s": round(tx, 1),
        "per_agent_in_hz": round(rx / n / tick_hz, 2) if tick_hz else math.nan,
        "per_agent_out_hz": round(tx / n / tick_hz, 2) if tick_hz else math.nan,
        "latency_ms": {
            "edges": len(edges),
            "p50_of_means": round(q(means, 0.5), 1),
            "p99_of_means": round(q(means, 0.99), 1),
            "worst_max": round(max((e["max_s"] * 1000 for e in edges), default=0), 1),
        },
        "load_1min": round(load, 2),
    }


COLUMNS = (
    ("agents", "N"),
    ("flying", "fly"),
    ("speed", "speed"),
    ("tick_hz_wall", "tick/s"),
    ("overruns", "overrun"),
    ("cpu_ms_per_tick", "ms/tick"),
    ("cores_per_agent_at_rate", "cpu/sim_s"),
    ("cpu_cores_used", "agents"),
    ("sim_cores", "sim"),
    ("broker_cores", "broker"),
    ("total_cores", "cores"),
    ("broker_in_per_s", "in/s"),
    ("broker_out_per_s", "out/s"),
    ("per_agent_in_hz", "in/tick"),
    ("per_agent_out_hz", "out/tick"),
    ("flying_after_s", "start s"),
    ("load_1min", "load"),
)


def table(rows: list[dict]) -> str:
    head = [c[1] for c in COLUMNS] + ["lat p50/p99/max sim ms"]
    lines = ["  ".join(f"{h:>9}" for h in head)]
    for r in rows:
        lat = r["latency_ms"]
        cells = [f"{r[k]:>9}" for k, _ in COLUMNS]
        cells.append(f"{lat['p50_of_means']}/{lat['p99_of_means']}/{lat['worst_max']}")
        lines.append("  ".join(cells))
    return "\n".join(lines)


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def broker_capacity(pubs: int, subs: int, messages: int, tmp: Path) -> dict:
    """How fast one Mosquitto relays 68-byte QoS 0 messages on this machine, driven by its
    own C clients (``mosquitto_pub -l``, ``mosquitto_sub``) so the clients are not the
    bottleneck a Python client would be: ``pubs`` publishers each send ``messages`` on
    their own topic as fast as they can; ``subs`` subscribers each take every topic
    (fan-out ``subs``). Rates are what the subscribers received over the wall time from
    the first publisher's start to the last subscriber's last message; QoS 0 messages the
    publishers or the broker dropped show as ``delivered_fraction`` < 1. The C publishers
    are slow on a loaded machine, so the rate is a floor; ``relayed_per_broker_cpu_s`` —
    messages delivered per CPU second of the broker process — is the broker's own cost,
    what a core of it can carry whatever drives it."""
    port = free_port_block(1)
    conf = tmp / "cap.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        "max_queued_messages 0\nlog_type error\n"
    )
    broker = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL)
    total = pubs * messages
    try:
        time.sleep(0.5)
        sub_cmd = ["mosquitto_sub", "-p", str(port), "-t", "cap/+/state"]
        outs = [tmp / f"sub{k}.txt" for k in range(subs)]
        readers = []
        for f in outs:
            with f.open("wb") as fh:
                readers.append(subprocess.Popen(sub_cmd, stdout=fh))
        time.sleep(1.0)
        line = b"x" * 67 + b"\n"  # 68 bytes on the wire, as an agent's state
        body = line * messages
        t0, cpu0 = time.monotonic(), _proc_cpu(broker.pid)
        writers = [
            subprocess.Popen(
                ["mosquitto_pub", "-p", str(port), "-t", f"cap/{k}/state", "-l", "-q", "0"],
                stdin=subprocess.PIPE,
            )
            for k in range(pubs)
        ]
        for w in writers:
            w.stdin.write(body)
            w.stdin.close()
        for w in writers:
            w.wait(300)
        # the relay is done when no subscriber's output grows for 1 s
        sizes, t_end = None, time.monotonic()
        while time.monotonic() - t_end < 1.0:
            now = [f.stat().st_size for f in outs]
            if now != sizes:
                sizes, t_end = now, time.monotonic()
            time.sleep(0.1)
        broker_cpu = _proc_cpu(broker.pid) - cpu0
        for r in readers:
            r.terminate()
            r.wait(10)
        got = [f.stat().st_size // len(line) for f in outs]
        wall = t_end - t0
    finally:
        broker.terminate()
        broker.wait(10)
    return {
        "publishers": pubs,
        "subscribers": subs,
        "messages": total,
        "delivered_fraction": round(min(got) / total, 4),
        "in_per_s": round(max(got) / wall),
        "out_per_s": round(sum(got) / wall),
        "broker_cpu_s": round(broker_cpu, 2),
        "relayed_per_broker_cpu_s": round(sum(got) / broker_cpu) if broker_cpu else None,
        "wall_s": round(wall, 2),
        "load_1min": round(os.getloadavg()[0], 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 100])
    p.add_argument("--seconds", type=float, default=20.0, help="measured wall seconds")
    p.add_argument("--dt", type=float, default=0.05, help="control period, s")
    p.add_argument("--speed", default="auto", help="sim seconds per wall second, or auto")
    p.add_argument("--cores", type=float, default=1.0, help="cores the auto speed budgets")
    p.add_argument("--per-worker", type=int, default=25, help="agents per process")
    p.add_argument("--startup", type=float, default=180.0, help="wall s to get flying")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--keep", metavar="DIR", help="keep the run's files (logs) in DIR")
    p.add_argument(
        "--broker-capacity",
        type=int,
        nargs=3,
        metavar=("PUBS", "SUBS", "MSGS"),
        help="instead: the broker's relay rate (C clients; e.g. 10 4 20000)",
    )
    p.add_argument("--worker", metavar="SPEC", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker_main(args.worker)
    # SIGTERM as SIGINT: the finally blocks stop the broker, simulator and workers
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.broker_capacity:
        with tempfile.TemporaryDirectory() as d:
            row = broker_capacity(*args.broker_capacity, Path(d))
        print(json.dumps(row))
        if args.json:
            Path(args.json).write_text(json.dumps(row, indent=1))
        return 0
    rows = []
    d = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-agents-"))
    d.mkdir(parents=True, exist_ok=True)
    try:
        for n in args.sizes:
            rows.append(run_size(n, args, d))
            print(table(rows[-1:]).splitlines()[-1] if rows[1:] else table(rows), flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(d, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
