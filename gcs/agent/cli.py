"""``python -m gcs agent``: the options of one formation agent and its run."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math

log = logging.getLogger("gcs.agent")

DESCRIPTION = (
    "Fly one vehicle as a formation agent: read its autopilot over MAVLink, publish its "
    "time-stamped state on MQTT, hear its in-neighbours' states and send it its own row of "
    "the formation law, computed at the delays measured from the time stamps. Holds when it "
    "loses every neighbour or the broker; commands HOLD on SIGINT/SIGTERM."
)

EPILOG = """examples:
  python -m vehicle_sim --mission missions/paper-section4.yaml &      # six SITL vehicles
  T0=$(python -c 'import time; print(time.time() + 15)')
  for k in 1 2 3 4 5 6; do
    python -m gcs agent --mission missions/paper-section4.yaml --vehicle $k \\
      --mavlink udpin://0.0.0.0:$((14539 + k)) --mqtt mqtt://127.0.0.1 --start-at $T0 &
  done

docs/agents.md: payload, topics, clocks, what an agent does on loss."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", required=True, metavar="FILE", help="mission YAML file")
    p.add_argument("--vehicle", required=True, type=int, metavar="ID", help="vehicle id (sysid)")
    p.add_argument(
        "--mavlink",
        default="udpin://0.0.0.0:14540",
        metavar="URL",
        help="the vehicle's link, udpin://HOST:PORT or udpout://HOST:PORT "
        "(default udpin://0.0.0.0:14540)",
    )
    p.add_argument("--mqtt", required=True, metavar="URL", help="broker, mqtt://HOST[:PORT]")
    p.add_argument(
        "--start-at",
        type=float,
        metavar="UNIX_S",
        help="UNIX time of mission time 0, the same for every agent (default: the retained "
        "start message on formation/FLEET/agents/start, as `gcs serve --agents` sends it)",
    )
    p.add_argument(
        "--mode",
        choices=("corrected", "paper", "basic"),
        help="control law (default: the mission's mode, corrected unless it names one)",
    )
    p.add_argument(
        "--projection",
        choices=("tangential", "paper", "off"),
        help="constraint projection (default: the mode's)",
    )
    p.add_argument(
        "--inject-delays",
        action="store_true",
        help="read neighbours at least the mission's delay old (default: the measured delay)",
    )
    p.add_argument(
        "--mission-keys",
        metavar="DIR",
        help="take the supervisor's mission (gcs serve --agents) only when signed by an "
        "operator's Ed25519 public key (*.pub, PEM) in DIR",
    )
    p.add_argument(
        "--supervisor-keys",
        metavar="DIR",
        help="take an in-flight switch or cancel only when signed by the supervisor's "
        "Ed25519 public key (*.pub, PEM) in DIR (gcs serve --agents --supervisor-key)",
    )
    p.add_argument(
        "--agent-key",
        metavar="FILE",
        help="sign this agent's switch acks with its Ed25519 private key (PEM, mode 0600); "
        "the supervisor takes them with --agent-keys DIR holding the public key as ID.pub",
    )
    p.add_argument(
        "--replay-state",
        metavar="FILE",
        help="keep the newest supervisor message taken (per fleet) in FILE, written "
        "atomically, so a restarted agent refuses replays of what it already took "
        "(one file per agent; with --supervisor-keys)",
    )
    p.add_argument(
        "--in-force-max-age",
        type=float,
        default=None,
        metavar="S",
        help="with --supervisor-keys: take a retained mission time 0 only while the "
        "supervisor's signed attestation that it is in force is at most S old (default 6: "
        "three of its 2 s refreshes; docs/agents.md)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="mission seconds to fly")
    p.add_argument("--forever", action="store_true", help="fly until SIGINT/SIGTERM")
    p.add_argument(
        "--lost-after",
        type=float,
        default=1.0,
        metavar="S",
        help="a neighbour silent this long leaves the law (default 1)",
    )
    p.add_argument(
        "--hold-after",
        type=float,
        default=2.0,
        metavar="S",
        help="without neighbours or broker this long, command HOLD (default 2)",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="give up if the vehicle is not ready after S seconds (default 60)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="mission seconds per wall second, for simulated fleets run at vehicle_sim "
        "--speed X (every agent and --start-at then use the scaled time base, docs/agents.md)",
    )


def cmd_agent(args, mqtt_settings) -> int:
    from fcbase.yamlsource import read_source
    from gcs.agent.agent import AgentOptions, FormationAgent, agent_clock
    from gcs.agent.in_force import IN_FORCE_MAX_AGE
    from gcs.agent.mission_msg import body_tag
    from gcs.mission.compile import load_mission_text
    from gcs.service.signed import load_private_key, load_public_keys

    if not (math.isfinite(args.speed) and args.speed > 0):
        raise SystemExit("--speed must be a finite number > 0")
    max_age = IN_FORCE_MAX_AGE if args.in_force_max_age is None else args.in_force_max_age
    if not (math.isfinite(max_age) and max_age > 0):
        raise SystemExit("--in-force-max-age must be a finite number > 0")
    clock, unix = agent_clock(args.speed)
    began = clock.now()
    text = read_source(args.mission)
    sc = load_mission_text(text, args.mission)
    validation_s = clock.now() - began  # the supervisor sizes its switch windows from it
    opt = AgentOptions(
        vehicle=args.vehicle,
        mqtt=mqtt_settings,
        mavlink=args.mavlink,
        mode=args.mode,
        projection=args.projection,
        start_at=args.start_at,
        inject_delays=args.inject_delays,
        duration=math.inf if args.forever else args.duration,
        lost_after=args.lost_after,
        hold_after=args.hold_after,
        connect_timeout=args.connect_timeout,
        mission_keys=load_public_keys(args.mission_keys) if args.mission_keys else (),
        supervisor_keys=load_public_keys(args.supervisor_keys) if args.supervisor_keys else (),
        agent_key=load_private_key(args.agent_key) if args.agent_key else None,
        replay_state=args.replay_state,
        in_force_max_age=max_age,
    )
    if opt.supervisor_keys and opt.replay_state is None:
        log.warning(
            "--supervisor-keys without --replay-state: a restarted agent does not know what "
            "it took, a signed message of the last 10 s could be replayed to it once"
        )
    # the tag of the text without an operator's signature line: the same for an agent
    # given the signed file and one given the unsigned one (gcs.agent.mission_msg)
    agent = FormationAgent(sc, opt, clock, unix, tag=body_tag(text), text=text)
    agent.validation_s = validation_s

    async def main() -> None:
        import signal

        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, agent.request_stop)
        await agent.run()

    asyncio.run(main())
    return 0
