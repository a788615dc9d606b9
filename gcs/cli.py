"""Command line of the formation toolkit: ``python -m gcs <command>``.

Thin: parse arguments, configure logging, call into the packages.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from gcs.errors import FormationError

log = logging.getLogger("gcs")

SUMMARY_ROWS = (
    ("formation error (m)", "formation_error_m", "{:.3g}"),
    ("velocity error (m/s)", "velocity_error_mps", "{:.3g}"),
    ("altitude error (m)", "altitude_error_m", "{:.3g}"),
    ("converged (< 0.5 m) at (s)", "convergence_time_s", "{:.2f}"),
    ("speed violations", "violations.speed", "{}"),
    ("accel violations", "violations.accel", "{}"),
    ("heading-rate violations", "violations.heading_rate", "{}"),
    ("climb-rate violations", "violations.climb_rate", "{}"),
    ("climb-accel violations", "violations.climb_accel", "{}"),
    ("steps", "steps", "{}"),
    ("wall time (s)", "wall_time_s", "{:.2f}"),
    ("x real time", None, "{:.0f}"),
    ("control ticks overrun", "overruns", "{}"),
    ("achieved speed (x)", "achieved_speed", "{:.2f}"),
)


def _get(summary: dict, key: str | None):
    if key is None:
        return summary["sim_time_s"] / max(summary["wall_time_s"], 1e-12)
    cur = summary
    for part in key.split("."):
        if part not in cur:
            return _ABSENT  # e.g. overruns of an offline run
        cur = cur[part]
    return cur


_ABSENT = object()


def format_summaries(summaries: list[dict], titles: list[str]) -> str:
    """A table with one column per run (the terminal summary)."""
    width = max(len(r[0]) for r in SUMMARY_ROWS) + 2
    colw = max(14, *(len(t) + 2 for t in titles))
    lines = [" " * width + "".join(t.rjust(colw) for t in titles)]
    for label, key, fmt in SUMMARY_ROWS:
        cells = []
        for s in summaries:
            v = _get(s, key)
            text = "-" if v is _ABSENT else "never" if v is None else fmt.format(v)
            cells.append(text.rjust(colw))
        lines.append(label.ljust(width) + "".join(cells))
    return "\n".join(lines)


def _add_override_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--delay-scale", type=float, help="multiply every delay by C")
    p.add_argument(
        "--uniform-delay",
        type=float,
        metavar="T",
        help="every delay (self included) constant T seconds",
    )
    p.add_argument("--no-switch", action="store_true", help="fly the union graph, no switching")
    p.add_argument("--duration", type=float, help="override the mission duration (s)")


def _load(args):
    from gcs.mission import load_mission
    from gcs.scenario import with_overrides

    sc = load_mission(args.mission)
    return with_overrides(
        sc,
        delay_scale=args.delay_scale,
        uniform_delay=args.uniform_delay,
        no_switch=args.no_switch,
        duration=args.duration,
    )


def cmd_check(args) -> int:
    from gcs.analysis import check_scenario, format_report
    from gcs.mission import load_mission

    sc = load_mission(args.mission)
    rep = check_scenario(sc)
    print(format_report(sc, rep))
    return 0


def cmd_offline(args) -> int:
    from gcs.offline.run import run_and_write

    sc = _load(args)
    out = Path(args.out)
    result, paths = run_and_write(
        sc, out, args.mode, args.projection, progress=not args.no_progress, plots=not args.no_plots
    )
    s = result.summary()
    print(format_summaries([s], [f"{s['mode']}/{s['projection']}"]))
    print(
        f"report: {paths['summary']}"
        + (f", plots: {paths['figure3']}" if "figure3" in paths else "")
    )
    return 0


def cmd_compare(args) -> int:
    """Fly the same mission in several modes and print them side by side."""
    from gcs.offline.run import compare_plot, run_and_write

    sc = _load(args)
    out = Path(args.out)
    results = []
    for mode in args.modes:
        r, _ = run_and_write(
            sc, out / mode, mode, None, progress=not args.no_progress, plots=not args.no_plots
        )
        results.append(r)
    summaries = [r.summary() for r in results]
    print(f"{sc.name}: {sc.n} vehicles, {sc.duration:g} s simulated, Δt = {sc.dt:g} s")
    print(format_summaries(summaries, [f"{s['mode']}/{s['projection']}" for s in summaries]))
    (out / "comparison.json").write_text(
        json.dumps({s["mode"]: s for s in summaries}, indent=2) + "\n"
    )
    plot = compare_plot(results, out) if not args.no_plots else None
    print(f"reports: {out}/<mode>/summary.json" + (f"; side-by-side plot: {plot}" if plot else ""))
    return 0


def _link_table(links: list[dict]) -> str:
    rows = [
        f"{'vehicle':>8} {'samples':>8} {'lost':>6} {'loss %':>7} {'age p50 ms':>11} "
        f"{'age p99 ms':>11} {'bad in':>7}"
    ]
    for lk in links:
        bad = sum(lk["decode"][k] for k in ("bad_crc", "malformed", "unknown_msgid"))
        rows.append(
            f"{lk['sysid']:>8} {lk['position_samples']:>8} {lk['lost_estimate']:>6} "
            f"{100 * lk['loss_fraction']:>7.2f} {1e3 * lk['age_p50_s']:>11.1f} "
            f"{1e3 * lk['age_p99_s']:>11.1f} {bad:>7}"
        )
    return "\n".join(rows)


def cmd_demo(args) -> int:
    """SITL fleet + link emulator + formation service, end to end on loopback."""
    import asyncio

    from gcs.mission import load_mission
    from gcs.offline.outputs import write_run
    from gcs.offline.plots import figure3
    from gcs.service.demo import DemoOptions, fly

    sc = load_mission(args.mission)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    opt = DemoOptions(
        mode=args.mode,
        delay_scale=args.delay_scale,
        loss=args.loss,
        speed=args.speed,
        lockstep=not args.no_lockstep,
        vehicle_port=args.vehicle_port,
        gcs_port=args.gcs_port,
        run_dir=out,
        duration=args.duration,
        progress=not args.no_progress,
        signing_key=Path(args.signing_key) if args.signing_key else None,
    )
    print(
        f"flying {sc.name}: {sc.n} SITL vehicles, link emulator (delays x{args.delay_scale:g}, "
        f"loss {100 * args.loss:g} %), service in {args.mode or sc.mode} mode, "
        + (
            f"wall clock at {opt.pace:g}x real time"
            if not opt.lockstep
            else "lockstep (sim time; "
            + (
                "as fast as the machine allows)"
                if opt.pace == float("inf")
                else f"at most {opt.pace:g}x)"
            )
        )
    )
    result, emu = asyncio.run(fly(sc, opt))
    result.extra["link_emulator"] = emu
    paths = write_run(result, out)
    if result.record_states is not None:
        paths["figure3"] = figure3(result, out / "figure3.png")
    s = result.summary()
    print(format_summaries([s], [f"{s['mode']}/{s['projection']} (network)"]))
    print("per-link telemetry measured by the service:")
    print(_link_table(result.extra["links"]))
    print(
        f"report: {paths['summary']}, tlog: {out / 'flight.tlog'}"
        + (f", plots: {paths['figure3']}" if "figure3" in paths else "")
    )
    return 0


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    return lat, lon, alt


async def _run_cancellable(coro_factory):
    """Run a service coroutine; SIGINT/SIGTERM cancel it (it then commands HOLD)."""
    import asyncio
    import contextlib
    import signal

    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, task.cancel)
    return await coro_factory()


def cmd_serve(args) -> int:
    """The formation service daemon against real (or simulated) MAVLink vehicles."""
    import asyncio
    import math

    from gcs.mission import load_mission
    from gcs.offline.outputs import write_run
    from gcs.offline.plots import figure3
    from gcs.service.service import DEFAULT_ORIGIN, FormationService, ServiceOptions
    from protocol.clock import WallClock
    from protocol.linkemu import ScaledClock

    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    start = 0.0
    persisted = run_dir / "mission.yaml"
    if args.resume and not persisted.exists() and args.mission:
        print(f"--resume: nothing persisted in {run_dir} yet; flying {args.mission}")
    if args.resume and (persisted.exists() or not args.mission):
        import json as _json

        if not persisted.exists():
            raise FormationError(f"--resume: no {persisted} to resume")
        sc = load_mission(persisted)
        progress = run_dir / "progress.json"
        if progress.exists():
            start = float(_json.loads(progress.read_text())["mission_time_s"])
        print(f"resuming {sc.name} at mission time {start:.2f} s")
    elif args.mission:
        sc = load_mission(args.mission)
    else:
        raise FormationError("give --mission FILE (or --resume with a run directory)")
    mqtt = None
    if args.mqtt:
        from gcs.service.mqtt import MqttSettings

        mqtt = MqttSettings.from_url(
            args.mqtt,
            args.fleet,
            username=args.mqtt_username,
            password=args.mqtt_password,
            ca_file=args.mqtt_ca,
        )
    lockstep = {}
    if args.lockstep:
        from protocol.clock import SimClock

        # sim time of the fleet, followed from its telemetry (vehicle_sim --lockstep)
        clock = SimClock(sc.dt, speed=math.inf)
        lockstep = {
            "lockstep": True,
            "follow_vehicle_time": True,
            "lockstep_lead": args.lockstep_lead,
            "lockstep_horizon": args.lockstep_horizon,
        }
    else:
        clock = WallClock() if args.speed == 1 else ScaledClock(args.speed)
    duration = math.inf if args.forever else args.duration
    opts = ServiceOptions(
        mode=args.mode,
        projection=args.projection,
        vehicles=tuple(args.vehicles) if args.vehicles else None,
        base_port=args.base_port,
        origin=args.origin or DEFAULT_ORIGIN,
        run_dir=run_dir,
        duration=duration,
        connect_timeout=args.connect_timeout,
        mqtt=mqtt,
        start_mission_time=start,
        signing_key=args.signing_key,
        requested_speed=None if args.lockstep else args.speed,
        **lockstep,
    )
    svc = FormationService(sc, opts, clock)
    code = 0
    try:
        result = asyncio.run(_run_cancellable(svc.run))
    except (KeyboardInterrupt, asyncio.CancelledError):
        result = svc.result()
        code = 130
    paths = write_run(result, run_dir)
    if result.record_states is not None:
        figure3(result, run_dir / "figure3.png")
    print(format_summaries([result.summary()], ["network"]))
    print(f"run directory: {run_dir} ({paths['summary'].name}, flight.tlog, figure3.png)")
    return code


def cmd_report(args) -> int:
    """Draw the Fig. 3 panels of a run directory (offline or networked)."""
    from gcs.offline.outputs import read_series
    from gcs.offline.plots import figure3

    run_dir = Path(args.run_dir)
    series = run_dir / "series.npz"
    if not series.exists():
        raise FormationError(f"{series} not found: not a run directory")
    result = read_series(series)
    out = figure3(result, run_dir / "figure3.png")
    print(f"wrote {out}")
    return 0


def cmd_upload(args) -> int:
    """Validate a mission locally, publish it, wait for the daemon's ack."""
    import asyncio

    from gcs.mission import load_mission
    from gcs.service.upload import upload

    try:
        load_mission(args.mission)
    except FormationError as err:
        print(f"rejected locally:\n{err}", file=sys.stderr)
        return 1
    ack = asyncio.run(
        upload(Path(args.mission).read_bytes(), args.mqtt, args.fleet, timeout=args.timeout)
    )
    if ack is None:
        print(f"no ack from fleet {args.fleet!r} within {args.timeout:g} s", file=sys.stderr)
        return 1
    if ack["accepted"]:
        print(f"accepted: {ack['mission']} (fleet {args.fleet})")
        return 0
    print("rejected by the daemon:", file=sys.stderr)
    for e in ack["errors"]:
        print(f"  {e}", file=sys.stderr)
    return 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gcs", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check", help="validate a mission and analyse its graphs and delays")
    c.add_argument("mission")
    c.set_defaults(func=cmd_check)

    o = sub.add_parser("offline", help="simulate a mission offline and write a report")
    o.add_argument("mission")
    o.add_argument("--out", required=True, help="output directory")
    o.add_argument("--mode", choices=("corrected", "paper", "basic"))
    o.add_argument("--projection", choices=("tangential", "paper", "off"))
    o.add_argument("--no-progress", action="store_true")
    o.add_argument("--no-plots", action="store_true")
    _add_override_args(o)
    o.set_defaults(func=cmd_offline)

    m = sub.add_parser("compare", help="simulate a mission offline in several modes, side by side")
    m.add_argument("mission")
    m.add_argument("--out", required=True)
    m.add_argument(
        "--modes",
        nargs="+",
        default=["corrected", "paper"],
        choices=("corrected", "paper", "basic"),
    )
    m.add_argument("--no-progress", action="store_true")
    m.add_argument("--no-plots", action="store_true")
    _add_override_args(m)
    m.set_defaults(func=cmd_compare)
    sv = sub.add_parser("serve", help="run the formation service against MAVLink vehicles")
    sv.add_argument("--mission", help="mission YAML (optional with --resume)")
    sv.add_argument(
        "--resume",
        action="store_true",
        help="fly the mission persisted in --run-dir from where it was",
    )
    sv.add_argument("--mqtt", metavar="URL", help="mqtt://[user:pass@]HOST[:PORT] control plane")
    sv.add_argument("--fleet", default="default", help="fleet name in the MQTT topics")
    sv.add_argument("--mqtt-username")
    sv.add_argument("--mqtt-password")
    sv.add_argument("--mqtt-ca", help="CA file for mqtts:// (TLS)")
    sv.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key file: sign all, reject unsigned/replayed input",
    )
    sv.add_argument(
        "--vehicles",
        nargs="+",
        metavar="URL",
        help="one udpin://HOST:PORT or udpout://HOST:PORT per vehicle, fleet order "
        "(default udpin://0.0.0.0:BASE+k-1)",
    )
    sv.add_argument("--base-port", type=int, default=14540)
    sv.add_argument("--run-dir", default="runs/latest")
    sv.add_argument("--mode", choices=("corrected", "paper", "basic"))
    sv.add_argument("--projection", choices=("tangential", "paper", "off"))
    sv.add_argument("--origin", type=_origin, help="common frame origin LAT,LON,ALT")
    sv.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="sim seconds per wall second (for sped-up simulated fleets)",
    )
    sv.add_argument("--duration", type=float, help="mission seconds to fly (default: mission)")
    sv.add_argument("--forever", action="store_true", help="fly until SIGINT/SIGTERM")
    sv.add_argument("--connect-timeout", type=float, default=60.0)
    sv.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated fleets only (vehicle_sim --lockstep): run on the fleet's sim time, "
        "followed from its telemetry; the fleet steps only when the setpoints are in",
    )
    sv.add_argument(
        "--lockstep-lead",
        type=int,
        default=0,
        metavar="STEPS",
        help="lockstep: setpoints are for this many steps ahead (>= the uplink delay)",
    )
    sv.add_argument(
        "--lockstep-horizon",
        type=int,
        default=0,
        metavar="STEPS",
        help="lockstep: a tick waits for telemetry this many steps old (>= downlink delay)",
    )
    sv.set_defaults(func=cmd_serve)

    up = sub.add_parser("upload", help="upload a mission to a running daemon over MQTT")
    up.add_argument("mission")
    up.add_argument("--mqtt", required=True, metavar="URL")
    up.add_argument("--fleet", default="default")
    up.add_argument("--timeout", type=float, default=10.0)
    up.set_defaults(func=cmd_upload)

    rp = sub.add_parser("report", help="draw the Fig. 3 panels of a run directory")
    rp.add_argument("run_dir")
    rp.set_defaults(func=cmd_report)

    d = sub.add_parser("demo", help="fly a mission end to end: SITL fleet, link emulator, service")
    d.add_argument("--mission", default="missions/paper-section4.yaml")
    d.add_argument("--out", required=True)
    d.add_argument("--mode", choices=("corrected", "paper", "basic"))
    d.add_argument(
        "--delay-scale", type=float, default=1.0, help="multiply the emulated link delays by C"
    )
    d.add_argument("--loss", type=float, default=0.0, help="packet loss P on every link")
    d.add_argument(
        "--speed",
        type=float,
        default=None,
        help="sim seconds per wall second (default: as fast as possible in lockstep, 3 "
        "with --no-lockstep)",
    )
    d.add_argument(
        "--no-lockstep",
        action="store_true",
        help="pace the demo on the wall clock instead of lockstep (every tick must keep up; "
        "results then depend on the machine's load)",
    )
    d.add_argument("--duration", type=float, help="mission seconds to fly")
    d.add_argument("--vehicle-port", type=int, default=14540)
    d.add_argument("--gcs-port", type=int, default=14640)
    d.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign every MAVLink frame between the vehicles and the service",
    )
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except FormationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
