"""A mission's per-edge delays and loss on the agents' real path: the link emulator's TCP
proxy mode (:class:`protocol.linkemu.tcp.TcpLinkProxy`) between the agents and the broker.

Link k carries the broker connection of the mission's k-th vehicle (``vehicle_ids[k −
1]``): its agent connects to ``listen_port + k − 1`` instead of the broker. On the broker
→ agent direction of link i, a state message of vehicle j (topic
``formation/<fleet>/agents/<j>/state``) is held for the mission's delay of the edge j → i,
τ_ij(t) of its delay class, t the proxy's sim time since ``epoch``; the edges are the union
over the mission's topologies (each edge has one class). Everything else passes at once:
the agent's own publications, statuses, the start message, the MQTT control packets.
Loss (``loss``) becomes TCP retransmission delay on those edges (module
:mod:`protocol.linkemu.tcp`).

What is not emulated here: the self delay τ_ii (the agent reads its own vehicle over
MAVLink, not over the broker; ``gcs agent --inject-delays`` applies it), and the broker's own
latency, which comes on top (measured: the agents report arrival − stamp per edge).

Run: ``python -m gcs.agent.netem --mission FILE --fleet NAME --broker 127.0.0.1:1883
--listen-port 18830`` (``--help``); SIGINT/SIGTERM stops it and prints its counters.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import signal
import sys
from collections.abc import Hashable

from fcbase.errors import FormationError
from gcs.agent.agent import SCALED_EPOCH
from gcs.core.scenario import Scenario
from protocol.clock import ScaledClock, WallClock
from protocol.faults import DirectionFaults
from protocol.faultspec import DirectionSpec
from protocol.linkemu.mqttframes import PUBLISH, Packet
from protocol.linkemu.tcp import FROM_BROKER, TcpLinkProxy

__all__ = ["edge_faults", "main", "mission_proxy"]

log = logging.getLogger("gcs.agent.netem")


def edge_faults(
    sc: Scenario, *, loss: float = 0.0, delay_scale: float = 1.0
) -> dict[tuple[int, int], DirectionFaults]:
    """The faults of every edge, by (from id, to id): the delay class of the edge in the
    mission (scaled by ``delay_scale``) and a loss probability."""
    out = {}
    for (s, d), c in sc.links.items():
        spec = DirectionSpec.model_validate({"delay": sc.delay_classes[c].as_spec(), "loss": loss})
        out[(sc.vehicle_ids[s], sc.vehicle_ids[d])] = spec.faults(delay_scale)
    return out


def mission_proxy(
    sc: Scenario,
    fleet: str,
    broker: tuple[str, int],
    *,
    loss: float = 0.0,
    delay_scale: float = 1.0,
    **kwargs,
) -> TcpLinkProxy:
    """The proxy for ``sc``'s agents of ``fleet``; ``kwargs`` go to :class:`TcpLinkProxy`
    (listen address, clock, epoch, seed, retransmit)."""
    faults = edge_faults(sc, loss=loss, delay_scale=delay_scale)
    ids = sc.vehicle_ids
    prefix = f"formation/{fleet}/agents/"

    def route(link: int, direction: int, packet: Packet) -> Hashable | None:
        if direction != FROM_BROKER or packet.kind != PUBLISH or packet.topic is None:
            return None
        topic = packet.topic
        if not (topic.startswith(prefix) and topic.endswith("/state")):
            return None
        sender = topic[len(prefix) : -len("/state")]
        if not sender.isdigit() or len(sender) > 3:
            return None
        edge = (int(sender), ids[link - 1])
        return edge if edge in faults else None

    def faults_for(link: int, direction: int, key: Hashable) -> DirectionFaults:
        return faults[key]  # type: ignore[index]

    for (j, i), f in sorted(faults.items()):
        log.info("edge %d -> %d: %s", j, i, f.describe() or "no faults")
    return TcpLinkProxy(sc.n, broker, route, faults_for, **kwargs)


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not host or not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m gcs.agent.netem",
        description="Hold the agents' MQTT state messages for their mission's per-edge "
        "delays: one TCP proxy port per vehicle between the agents and the broker.",
    )
    p.add_argument("--mission", required=True, metavar="FILE")
    p.add_argument("--fleet", required=True, metavar="NAME", help="the agents' --fleet")
    p.add_argument("--broker", type=_host_port, default=("127.0.0.1", 1883), metavar="HOST:PORT")
    p.add_argument("--listen-host", default="127.0.0.1", metavar="HOST")
    p.add_argument(
        "--listen-port",
        type=int,
        required=True,
        metavar="PORT",
        help="the k-th vehicle of the mission connects to PORT + k - 1",
    )
    p.add_argument("--loss", type=float, default=0.0, help="per-message loss (retransmitted)")
    p.add_argument("--delay-scale", type=float, default=1.0, metavar="C")
    p.add_argument("--retransmit", type=float, default=0.2, metavar="S")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="as the agents'")
    p.add_argument(
        "--epoch-unix",
        type=float,
        metavar="S",
        help="time base reading of the delays' t = 0 (default: start; the agents' time base)",
    )
    p.add_argument("--stats-every", type=float, default=10.0, metavar="S")
    p.add_argument("--json", metavar="FILE", help="write the final counters as JSON")
    return p


async def _run(args, sc: Scenario) -> dict:
    # the agents' time base (UNIX s, scaled about SCALED_EPOCH at --speed X), so that
    # --epoch-unix is a reading of it, as the agents' --start-at
    wall = WallClock()
    start = SCALED_EPOCH + (wall.unix() - SCALED_EPOCH) * args.speed
    clock = ScaledClock(args.speed, wall=wall, start=start)
    proxy = mission_proxy(
        sc,
        args.fleet,
        args.broker,
        loss=args.loss,
        delay_scale=args.delay_scale,
        listen_host=args.listen_host,
        listen_port=args.listen_port,
        clock=clock,
        epoch=args.epoch_unix,
        seed=args.seed,
        retransmit=args.retransmit,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with proxy:
        log.info("ready")
        while not stop.is_set():
            try:
                async with asyncio.timeout(args.stats_every):
                    await stop.wait()
            except TimeoutError:
                s = proxy.stats()
                held = sum(r["packets"] for r in s["keys"])
                log.info("connections %s, messages held %d", s["open"], held)
        return proxy.stats()


def main(argv: list[str] | None = None) -> int:
    from gcs.mission import load_mission

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise SystemExit("--speed must be a finite number > 0")
    try:
        sc = load_mission(args.mission)
        stats = asyncio.run(_run(args, sc))
    except (FormationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(stats, indent=1)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
