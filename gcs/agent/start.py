"""``python -m gcs.agent.start``: publish a fleet's retained start message (mission time 0
``--in`` seconds ahead on the agents' time base), for fleets of agents without a supervisor
(the compose profile ``agents``; ``gcs serve --agents`` sends the same message).

The message is ``{"t0_unix": S, "mission_tag": "xxxxxxxx"}`` on
``formation/<fleet>/agents/start`` (retained, QoS 1; docs/agents.md); the tag is that of the
mission file given, which must be the agents' file byte for byte. With
``--supervisor-key FILE`` it also carries ``sent_unix`` and is signed with that Ed25519 key:
agents with ``--supervisor-keys`` take only such a one (docs/agents.md), and only while it
is attested in force: with a key the tool then stays, attesting it (retained on
``formation/<fleet>/agents/in_force``, :mod:`gcs.agent.in_force`) every 2 s until the
mission's duration is flown (``--attest-for S``: other than that), then clears both.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import logging
import math
import sys

import aiomqtt

from fcbase.errors import FormationError
from fcbase.yamlsource import read_source
from gcs.agent.agent import SCALED_EPOCH, agent_clock, start_topic
from gcs.agent.in_force import attest
from gcs.agent.mission_msg import encode_start
from gcs.agent.payload import mission_tag
from gcs.mission.compile import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.signed import load_private_key

log = logging.getLogger("gcs.agent.start")


def start_payload(text: str, t0: float, key=None, sent_unix: float = 0.0) -> bytes:
    """The start message; signed with the Ed25519 ``key`` (issued at ``sent_unix``) if given."""
    return encode_start(t0, mission_tag(text), key, sent_unix)


def time_base(unix: float, speed: float) -> float:
    """The agents' time base at UNIX time ``unix`` (scaled about SCALED_EPOCH at ``speed``)."""
    return unix if speed == 1.0 else SCALED_EPOCH + (unix - SCALED_EPOCH) * speed


async def publish(settings: MqttSettings, payload: bytes, attempts: int = 30) -> None:
    """Publish the start message, retrying while the broker is not up yet (1 s apart)."""
    for k in range(attempts):
        try:
            async with settings.client(f"start-{settings.fleet}", timeout=5.0) as c:
                await c.publish(start_topic(settings.fleet), payload, qos=1, retain=True)
                return
        except aiomqtt.MqttError as exc:
            if k == attempts - 1:
                raise
            log.warning("broker %s:%d: %s; again in 1 s", settings.host, settings.port, exc)
            await asyncio.sleep(1.0)


async def keep_in_force(settings: MqttSettings, key, what, until: float, speed: float) -> None:
    """Attest ``what`` = ``(sha256, tag, t0_unix)`` in force until the time base reads
    ``until`` (reconnecting while the broker is away), then clear the retained start
    message and attestation."""
    clock, wire_now = agent_clock(speed)
    while True:
        try:
            async with settings.client(f"start-{settings.fleet}", timeout=5.0) as c:
                await attest(c, settings.fleet, key, what, clock, wire_now, until)
                async with asyncio.timeout(5.0):
                    await c.publish(start_topic(settings.fleet), b"", qos=1, retain=True)
                return
        except (aiomqtt.MqttError, TimeoutError) as exc:
            log.warning("broker %s:%d: %s; again in 1 s", settings.host, settings.port, exc)
            await asyncio.sleep(1.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gcs.agent.start", description=__doc__)
    p.add_argument("--mission", required=True, metavar="FILE")
    p.add_argument("--mqtt", required=True, metavar="URL")
    p.add_argument("--fleet", default="demo", metavar="NAME")
    p.add_argument("--in", dest="ahead", type=float, default=10.0, metavar="S")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="as the agents'")
    p.add_argument(
        "--supervisor-key",
        metavar="FILE",
        help="sign the message with this Ed25519 private key (PEM, mode 0600), for agents "
        "started with --supervisor-keys, and stay to attest it in force (every 2 s) until "
        "the mission is flown",
    )
    p.add_argument(
        "--attest-for",
        type=float,
        metavar="S",
        help="with --supervisor-key: attest the start in force until mission time S "
        "(default: the mission's duration)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    import time

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if not (math.isfinite(args.ahead) and args.ahead >= 0):
        raise SystemExit("--in must be a finite number >= 0")
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise SystemExit("--speed must be a finite number > 0")
    if args.attest_for is not None and not (math.isfinite(args.attest_for) and args.attest_for > 0):
        raise SystemExit("--attest-for must be a finite number > 0")
    try:
        text = read_source(args.mission)
        sc = load_mission_text(text, args.mission)  # the agents refuse a bad file; so do we
        settings = MqttSettings.from_url(args.mqtt, args.fleet)
        key = load_private_key(args.supervisor_key) if args.supervisor_key else None
        now = time_base(time.time(), args.speed)
        t0 = now + args.ahead
        asyncio.run(publish(settings, start_payload(text, t0, key, now)))
        log.info("fleet %s: mission time 0 at %.3f (time base)", args.fleet, t0)
        if key is not None:
            tag = mission_tag(text)
            what = (hashlib.sha256(text.encode()).hexdigest(), tag, t0)
            until = t0 + (sc.duration if args.attest_for is None else args.attest_for)
            log.info("attesting it in force until mission time %.1f s", until - t0)
            asyncio.run(keep_in_force(settings, key, what, until, args.speed))
    except (FormationError, OSError, aiomqtt.MqttError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
