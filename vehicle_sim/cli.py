"""``python -m vehicle_sim``: a fleet of simulated PX4-like autopilots on UDP.

Examples::

    python -m vehicle_sim --count 3 --profile multicopter              # → 127.0.0.1:14540..14542
    python -m vehicle_sim --mission missions/paper-section4.yaml --speed 10
    python -m vehicle_sim --count 1 --listen 14580                     # MAVSDK udpout://…:14580
    python -m vehicle_sim --count 200 --target udpout://127.0.0.1:14550  # the fleet on one port
    python -m vehicle_sim --count 200 --target udpout://127.0.0.1:14550 --pack  # packed
    python -m vehicle_sim --count 1000 --per-link 250 --target udpout://127.0.0.1:14550 --pack
    python -m vehicle_sim --count 3 --signing-key ~/.config/formation/signing.key
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys
import textwrap
from collections.abc import Sequence

from fcbase.errors import FormationError
from protocol.clock import SimClock
from protocol.signing import default_state_path, load_key
from protocol.udp import parse_host_port
from vehicle_sim.ardupilot import parse_autopilots
from vehicle_sim.engine import PX4_DEFAULT_HOME, FleetConfig, SitlEngine
from vehicle_sim.profiles import PROFILES
from vehicle_sim.server import DEFAULT_PACK_BYTES, SitlServer
from vehicle_sim.telemetry import DEFAULT_RATES_HZ

__all__ = ["build_parser", "main"]

log = logging.getLogger("vehicle_sim")


def _speed(text: str) -> float:
    if text.lower() in ("inf", "max", "free"):
        return math.inf
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError("speed must be > 0 (or 'inf')")
    return v


def _home(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected LAT,LON,ALT (degrees, degrees, m)") from None
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError("latitude/longitude out of range")
    return (lat, lon, alt)


def _pair(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number in {text!r}") from None


EPILOG = """examples:
  python -m vehicle_sim --count 3 --profile multicopter       # to 127.0.0.1:14540..14542
  python -m vehicle_sim --mission missions/paper-section4.yaml --speed 3
  python -m vehicle_sim --count 1 --listen 14580              # for MAVSDK udpout://:14580
  python -m vehicle_sim --count 200 --target udpout://127.0.0.1:14550   # one port, whole fleet
  python -m vehicle_sim --count 200 --target udpout://127.0.0.1:14550 --pack   # packed
  python -m vehicle_sim --count 1000 --per-link 250 --pack \
      --target udpout://127.0.0.1:14550        # four links, ports 14550..14553, one process
  python -m vehicle_sim --count 3 --signing-key ~/.config/formation/signing.key"""
"""The examples at the end of --help."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m vehicle_sim",
        description=textwrap.fill(
            "Simulate a fleet of PX4-compatible MAVLink 2 autopilots over UDP (docs/sitl.md). "
            "Stops on SIGINT/SIGTERM or after --duration.",
            79,
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--count", type=int, metavar="N", help="number of vehicles (default 1, or the mission's)"
    )
    p.add_argument("--profile", choices=sorted(PROFILES), help="vehicle kind (default multicopter)")
    p.add_argument(
        "--autopilot",
        help="px4 (default), ardupilot (Copter or Plane by the profile; docs/sitl.md), mixed "
        "(alternating, PX4 first) or one name per vehicle, comma-separated; with --mission "
        "it overrides the mission's per-vehicle autopilot",
    )
    p.add_argument(
        "--mission", metavar="FILE", help="mission YAML: spawn its fleet at its initial states"
    )
    addr = p.add_mutually_exclusive_group()
    addr.add_argument(
        "--target",
        default=None,
        metavar="HOST:PORT",
        help="send vehicle k to HOST:PORT+k-1 (default 127.0.0.1:14540); "
        "udpout://HOST:PORT: the whole fleet to that one port from one socket, answering "
        "on it (for `gcs serve --vehicles udpin://0.0.0.0:PORT`)",
    )
    addr.add_argument(
        "--listen",
        metavar="PORT",
        help="vehicle k binds [HOST:]PORT+k-1 and answers its peers; udpin://HOST:PORT: "
        "the whole fleet on that one port",
    )
    p.add_argument(
        "--pack",
        type=int,
        nargs="?",
        const=DEFAULT_PACK_BYTES,
        default=None,
        metavar="BYTES",
        help="with the fleet on one port (udpout:// or udpin://): send each step's frames "
        "of the whole fleet in as few datagrams as fit BYTES (default "
        f"{DEFAULT_PACK_BYTES}) instead of one datagram per vehicle (docs/sitl.md)",
    )
    p.add_argument(
        "--no-rx-reorder",
        dest="rx_reorder",
        action="store_false",
        help="behind a receive backlog, take datagrams in wire order instead of the "
        "waiting setpoints first (docs/sitl.md)",
    )
    p.add_argument(
        "--per-link",
        type=int,
        metavar="M",
        help="with the fleet on one port (udpout:// or udpin://): M vehicles per MAVLink "
        "link, link c on PORT+c with system ids 1..M of its own, all links in this one "
        "process (a fleet above 254 vehicles; docs/sitl.md)",
    )
    p.add_argument(
        "--link",
        metavar="NAME",
        help="with a mission mapped onto several links (fleet.links): fly only the "
        "vehicles of link NAME",
    )
    p.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        metavar="X",
        help="sim seconds per wall second (default 1; 'inf': as fast as possible)",
    )
    p.add_argument(
        "--home",
        type=_home,
        default=PX4_DEFAULT_HOME,
        metavar="LAT,LON,ALT",
        help=f"fleet origin LAT,LON,ALT (default PX4's {','.join(map(str, PX4_DEFAULT_HOME))})",
    )
    p.add_argument(
        "--dt", type=float, metavar="S", help="physics step, s (default 0.01, or the mission's)"
    )
    p.add_argument(
        "--rate",
        type=_pair,
        action="append",
        default=[],
        metavar="MSG=HZ",
        help=f"stream rate, e.g. GLOBAL_POSITION_INT=10; streams: {', '.join(DEFAULT_RATES_HZ)}",
    )
    p.add_argument(
        "--param",
        type=_pair,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="initial parameter value for every vehicle, e.g. COM_OF_LOSS_T=1",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key file (32 raw bytes, 64 hex characters or a passphrase "
        "line): every vehicle signs what it sends and rejects unsigned or replayed frames",
    )
    p.add_argument(
        "--signing-link-id",
        type=int,
        default=0,
        metavar="ID",
        help="link id (0..255) in the vehicles' signatures (default 0)",
    )
    p.add_argument(
        "--signing-state",
        metavar="FILE",
        help="where the vehicles' signing timestamps persist across restarts, so that "
        "frames accepted before a restart stay replays after it (default: beside the key, "
        "KEYFILE.sitl-state.json)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="step each vehicle only once the service's setpoint for that step has arrived "
        "(SET_POSITION_TARGET_LOCAL_NED time_boot_ms names the step; use with "
        "`gcs serve --lockstep`); --speed is then an upper bound",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="lockstep: longest wait (wall s) for a step's setpoint before that vehicle "
        "runs on uncoupled (counted; default 5)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="stop after S sim seconds (default: run on)"
    )
    p.add_argument(
        "--bind",
        default="0.0.0.0",
        metavar="HOST",
        help="local address of the sockets with --target (default 0.0.0.0)",
    )
    p.add_argument(
        "--log-level",
        default="INFO",
        metavar="LEVEL",
        help="DEBUG, INFO, WARNING or ERROR (default INFO)",
    )
    return p


def _autopilots(spec: str, n: int) -> tuple[str, ...]:
    try:
        return parse_autopilots(spec, n)
    except ValueError as err:
        raise FormationError(str(err)) from None


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    """The fleet described by parsed arguments; raises FormationError on bad input."""
    rates = dict(args.rate)
    params = dict(args.param)
    key = load_key(args.signing_key) if args.signing_key else None
    state = None
    if key is not None:
        state = args.signing_state or default_state_path(args.signing_key, "sitl")
    signing: dict = {
        "signing_key": key,
        "signing_link_id": args.signing_link_id,
        "signing_state": state,
    }
    if args.mission:
        if args.per_link is not None:
            raise FormationError("--per-link is for --count fleets (a mission maps its links)")
        from gcs.mission import load_mission

        sc = load_mission(args.mission)
        if args.link is not None:
            sc = link_subset(sc, args.link)
        elif len(set(sc.sysids)) != sc.n:
            raise FormationError(
                f"{args.mission} maps its fleet onto links {sorted(set(sc.vehicle_link_names))} "
                "with repeated system ids: choose one with --link NAME"
            )
        if args.count is not None and args.count != sc.n:
            raise FormationError(f"--count {args.count} but the mission has {sc.n} vehicles")
        if args.profile is not None and args.profile != sc.profile:
            raise FormationError(f"--profile {args.profile} but the mission is {sc.profile}")
        if args.autopilot:
            signing["autopilots"] = _autopilots(args.autopilot, sc.n)
        cfg = FleetConfig.from_scenario(
            sc, origin=args.home, rates_hz=rates, params=params, **signing
        )
        if args.dt is not None:
            raise FormationError("--dt cannot override a mission's dt")
        return cfg
    if args.link is not None:
        raise FormationError("--link needs --mission")
    count = args.count if args.count is not None else 1
    links: tuple[int, ...] = ()
    if args.per_link is not None:
        if not 1 <= args.per_link <= 254:
            raise FormationError("--per-link must be 1..254 (MAVLink system ids per link)")
        if not _shared(args):
            raise FormationError("--per-link needs --target udpout://... or --listen udpin://...")
        links = tuple(k // args.per_link for k in range(count))
    return FleetConfig(
        autopilots=_autopilots(args.autopilot, count) if args.autopilot else (),
        count=count,
        profile=PROFILES[args.profile or "multicopter"],
        origin=args.home,
        dt=args.dt if args.dt is not None else 0.01,
        rates_hz=rates,
        params=params,
        signing_key=key,
        signing_link_id=args.signing_link_id,
        signing_state=state,
        links=links,
    )


def _shared(args: argparse.Namespace) -> bool:
    """Whether --target / --listen put the fleet on one port (udpout:// or udpin://)."""
    return str(args.listen or args.target or "").startswith(("udpin://", "udpout://"))


def link_subset(sc, name: str):
    """The vehicles of ``sc`` on its link ``name`` (a mission's ``fleet.links``), as a
    scenario of their own (ids, system ids, initial states; the rest unchanged)."""
    import dataclasses

    import numpy as np

    names = sc.vehicle_link_names
    if not names:
        raise FormationError(f"--link {name}: the mission maps no links (fleet.links)")
    rows = [i for i, ln in enumerate(names) if ln == name]
    if not rows:
        raise FormationError(f"--link {name}: no such link (links: {sorted(set(names))})")
    return dataclasses.replace(
        sc,
        vehicle_ids=tuple(sc.vehicle_ids[i] for i in rows),
        vehicle_sysids=tuple(sc.sysids[i] for i in rows),
        vehicle_links=tuple(sc.vehicle_links[i] for i in rows),
        vehicle_link_names=tuple(names[i] for i in rows),
        autopilots=tuple(sc.autopilots[i] for i in rows) if sc.autopilots else (),
        initial_state=np.asarray(sc.initial_state)[rows],
        formations={k: np.asarray(v)[rows] for k, v in sc.formations.items()},
        topologies={},
        links={},
    )


def endpoints_from_args(args: argparse.Namespace):
    """(target, listen, shared) of the parsed --target / --listen."""
    if args.listen is not None:
        if args.listen.startswith("udpin://"):
            return None, parse_host_port(args.listen[8:], default_host="0.0.0.0"), True
        return None, parse_host_port(args.listen, default_host="0.0.0.0"), False
    text = args.target or "127.0.0.1:14540"
    if text.startswith("udpout://"):
        return parse_host_port(text[9:]), None, True
    if "://" in text:
        raise ValueError(f"--target {text!r}: expected HOST:PORT or udpout://HOST:PORT")
    return parse_host_port(text), None, False


async def serve(
    engine: SitlEngine, server: SitlServer, duration: float | None = None, *, grace: float = 2.0
) -> None:
    """Run ``server`` until SIGINT/SIGTERM, or until sim time reaches ``duration``.

    The first signal stops the server; whatever still runs ``grace`` wall seconds later
    is cancelled, so the process ends within a few seconds of one signal in any state.
    """
    loop = asyncio.get_running_loop()
    stopping = asyncio.Event()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stopping.set)
            installed.append(sig)

    async def stop_after() -> None:
        assert duration is not None
        await engine.clock.sleep_until(duration)
        log.info("reached --duration %g s of sim time", duration)
        stopping.set()

    async def watch() -> None:
        await stopping.wait()
        server.stop()

    try:
        await server.open()  # a bind error surfaces here as itself
        async with asyncio.TaskGroup() as tg:
            run = tg.create_task(server.run(), name="sitl-server")
            run.add_done_callback(lambda _: stopping.set())
            side = [tg.create_task(watch(), name="sitl-signals")]
            if duration is not None:
                side.append(tg.create_task(stop_after(), name="sitl-duration"))
            await stopping.wait()
            # the server ends its own task group on stop(); bound the wait, then cancel
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(grace):
                    await asyncio.wait({run})
            if not run.done():
                log.warning("the server did not stop within %.1f s: cancelling it", grace)
                run.cancel()
            for task in side:
                task.cancel()  # the sim-time wait never returns once the physics has stopped
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
    st = server.stats()
    log.info(
        "stopped at sim t=%.2f s after %.2f s wall (x%.2f), %d overruns, %d lockstep waits expired",
        st.sim_time,
        st.wall_time,
        st.real_time_factor,
        st.overruns,
        st.lockstep_timeouts,
    )
    refused = {k: v for k, v in st.rejected.items() if v}
    log.info("refused/dropped input: %s", refused or "none")
    if st.setpoints_first:
        log.info("%d setpoint datagrams taken ahead of a receive backlog", st.setpoints_first)


def server_from_args(args: argparse.Namespace, engine: SitlEngine) -> SitlServer:
    """The fleet's server as parsed arguments ask (sockets open when it starts)."""
    target, listen, shared = endpoints_from_args(args)
    return SitlServer(
        engine,
        target=target,
        listen=listen,
        bind_host=args.bind,
        lockstep_timeout=args.lockstep_timeout,
        shared=shared,
        pack_bytes=args.pack,
        rx_reorder=args.rx_reorder,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        cfg = config_from_args(args)
        engine = SitlEngine(cfg, SimClock(cfg.dt, speed=args.speed), lockstep=args.lockstep)
        server = server_from_args(args, engine)
    except (FormationError, ValueError, OSError) as e:
        print(f"vehicle_sim: error: {e}", file=sys.stderr)
        return 2
    try:
        asyncio.run(serve(engine, server, args.duration))
    except OSError as e:
        print(f"vehicle_sim: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a signal before the handlers were installed
        return 130
    finally:
        if engine.signing_state is not None:
            engine.signing_state.close()
    return 0
