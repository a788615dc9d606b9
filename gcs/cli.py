"""Command line of the formation toolkit: ``python -m gcs <command>``.

Thin: parse arguments, configure logging, call into the packages.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

from fcbase.errors import FormationError
from gcs.agent import cli as agent_cli

log = logging.getLogger("gcs")

RUN_DIR = "runs/latest"
"""Where ``serve`` writes its run directory unless ``--run-dir`` says otherwise."""

SUMMARY_ROWS = (
    ("formation error (m)", "formation_error_m", "{:.3g}"),
    ("velocity error (m/s)", "velocity_error_mps", "{:.3g}"),
    ("altitude error (m)", "altitude_error_m", "{:.3g}"),
    ("converged (< 0.5 m) at (s)", "convergence_time_s", "{:.2f}"),
    ("diverged", "diverged", "{}"),
    ("speed violations", "violations.speed", "{}"),
    ("accel violations", "violations.accel", "{}"),
    ("heading-rate violations", "violations.heading_rate", "{}"),
    ("climb-rate violations", "violations.climb_rate", "{}"),
    ("climb-accel violations", "violations.climb_accel", "{}"),
    ("steps", "steps", "{}"),
    ("wall time (s)", "wall_time_s", "{:.2f}"),
    ("x real time", None, "{:.0f}"),
    ("control ticks", "control_ticks", "{}"),
    ("step slots skipped (setpoint held)", "skipped_ticks", "{}"),
    ("lockstep waits expired", "lockstep_waits_expired", "{}"),
    ("achieved speed (x)", "achieved_speed", "{:.2f}"),
)


def _get(summary: dict, key: str | None):
    if key is None:
        return summary["sim_time_s"] / max(summary["wall_time_s"], 1e-12)
    cur = summary
    for part in key.split("."):
        if part not in cur:
            return _ABSENT  # e.g. skipped ticks of an offline run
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
            if isinstance(v, bool):
                v = "yes" if v else "no"
            text = "-" if v is _ABSENT else "never" if v is None else fmt.format(v)
            cells.append(text.rjust(colw))
        lines.append(label.ljust(width) + "".join(cells))
    return "\n".join(lines)


def _add_law_args(p: argparse.ArgumentParser, projection: bool = True) -> None:
    """``--mode`` and (unless ``projection`` is False) ``--projection``: the control law
    and the constraint projection, defaulting to the mission's (offline, serve, demo)."""
    p.add_argument(
        "--mode",
        choices=("corrected", "paper", "basic"),
        help="control law: corrected (the paper repaired), paper (as printed) or basic "
        "(Eq. 8); default: the mission's mode, corrected unless it names one",
    )
    if projection:
        p.add_argument(
            "--projection",
            choices=("tangential", "paper", "off"),
            help="constraint projection: tangential (exact, corrected mode's default), "
            "paper (Eq. 15-22) or off; default: the mode's",
        )


def _add_allow_disconnected(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-disconnected",
        action="store_true",
        help="accept a switching cycle whose union has no directed spanning tree "
        "(an experiment: such a fleet cannot agree on a formation)",
    )


def _add_mqtt_args(p: argparse.ArgumentParser) -> None:
    """Fleet, credentials and TLS of the MQTT control plane (serve and upload)."""
    p.add_argument(
        "--fleet",
        default="default",
        metavar="NAME",
        help="fleet name in the MQTT topics formation/NAME/... (the same for serve and "
        "upload; default: default)",
    )
    p.add_argument(
        "--mqtt-username", metavar="USER", help="MQTT user name (or $FORMATION_MQTT_USERNAME)"
    )
    p.add_argument(
        "--mqtt-password-file",
        metavar="FILE",
        help="file whose first line is the MQTT password (or $FORMATION_MQTT_PASSWORD)",
    )
    p.add_argument(
        "--mqtt-password",
        metavar="PASSWORD",
        help="MQTT password on the command line (visible in ps: prefer the file or env)",
    )
    p.add_argument("--mqtt-ca", metavar="FILE", help="CA file for mqtts:// (TLS)")
    p.add_argument("--mqtt-cert", metavar="FILE", help="TLS client certificate (PEM)")
    p.add_argument("--mqtt-key", metavar="FILE", help="TLS client private key (PEM)")


def _mqtt_settings(args, *, serve: bool = False):
    from gcs.service.mqtt import MqttSettings

    extra = {}
    if serve:
        extra = {
            "max_upload_bytes": args.max_upload_bytes,
            "upload_timeout": args.upload_timeout,
            "allow_disconnected": args.allow_disconnected,
            "telemetry": args.mqtt_telemetry,
        }
        if args.upload_keys:
            from gcs.service.signed import load_public_keys

            extra["upload_keys"] = load_public_keys(args.upload_keys)
    if args.mqtt_password:
        log.warning("--mqtt-password is visible to every local user; use --mqtt-password-file")
    return MqttSettings.from_url(
        args.mqtt,
        args.fleet,
        username=args.mqtt_username,
        password=args.mqtt_password,
        password_file=args.mqtt_password_file,
        ca_file=args.mqtt_ca,
        cert_file=args.mqtt_cert,
        key_file=args.mqtt_key,
        **extra,
    )


def _add_override_args(p: argparse.ArgumentParser) -> None:
    _add_allow_disconnected(p)
    p.add_argument(
        "--delay-scale",
        type=float,
        metavar="C",
        help="multiply every delay of the mission by C (e.g. 10 for a harsh network)",
    )
    p.add_argument(
        "--uniform-delay",
        type=float,
        metavar="T",
        help="replace every delay (the self delay included) by a constant T seconds, "
        "for stability-margin scans",
    )
    p.add_argument(
        "--no-switch",
        action="store_true",
        help="fly the union of each switching cycle as one fixed graph",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulate S seconds instead of the mission's simulation.duration",
    )


def _load(args):
    from gcs.core.scenario import with_overrides
    from gcs.mission import load_mission

    sc = load_mission(args.mission, allow_disconnected=args.allow_disconnected)
    return with_overrides(
        sc,
        delay_scale=args.delay_scale,
        uniform_delay=args.uniform_delay,
        no_switch=args.no_switch,
        duration=args.duration,
    )


def cmd_check(args) -> int:
    """Graphs, delays and stability verdicts; exit 1 when the verdict is unstable."""
    from gcs.core.analysis import check_scenario, format_report
    from gcs.core.scenario import with_overrides
    from gcs.mission import load_mission

    sc = with_overrides(
        load_mission(args.mission, allow_disconnected=args.allow_disconnected),
        delay_scale=args.delay_scale,
        uniform_delay=args.uniform_delay,
        no_switch=args.no_switch,
    )
    rep = check_scenario(sc)
    print(format_report(sc, rep))
    return 1 if rep.verdict == "unstable" else 0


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


def _demo_agents(args) -> int:
    """``gcs demo --agents``: simulated fleet, one agent per vehicle, the supervisor."""
    import asyncio

    from fcbase.yamlsource import read_source
    from gcs.agent.demo import AGENTS_DT, AgentsDemoOptions, fly_agents, with_dt
    from gcs.service.mqtt import MqttSettings, validate_fleet
    from gcs.web.options import http_companions

    validate_fleet(args.fleet)
    dt = AGENTS_DT if args.dt is None else args.dt
    text, sc = with_dt(read_source(args.mission), dt, args.mission)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    speed = 1.0 if args.speed is None else args.speed
    opt = AgentsDemoOptions(
        mqtt=MqttSettings.from_url(args.mqtt, args.fleet),
        speed=speed,
        vehicle_port=args.vehicle_port,
        mode=args.mode,
        duration=args.duration,
        run_dir=out,
        companions=http_companions(args, out),
        progress=not args.no_progress,
        signed=not args.unsigned,
    )
    print(
        f"flying {sc.name}: {sc.n} SITL vehicles, one gcs agent each (dt {dt:g} s, the "
        f"mission's delays injected), broker {args.mqtt} fleet {args.fleet}, supervisor "
        f"here; wall clock at {speed:g}x (logs: {out / 'logs'}); "
        + ("unsigned" if args.unsigned else f"signed, keys in {out / 'keys'}")
    )
    held: list = []

    def on_stop(name: str) -> bool:
        if not held:
            return False
        held[0].request_stop(name)
        return True

    result = None
    try:
        result = asyncio.run(
            _run_until_signalled(lambda: fly_agents(sc, text, opt, held.append), on_stop)
        )
    except (KeyboardInterrupt, asyncio.CancelledError):
        if held and held[0].stopped_by is None:
            held[0].stopped_by = "SIGINT"
        if not held:
            return 130
    sup = held[0]
    code = _signal_exit_code(sup.stopped_by)
    result = result if result is not None else sup.result()
    if opt.progress:
        print(file=sys.stderr)
    paths = _write_outputs(result, out, figure=not code)
    _print_agents_run(result, out, paths, "agents")
    if sup.stopped_by:
        print(f"stopped by {sup.stopped_by} {sup.when()}")
        return code or 1
    return 0


def cmd_demo(args) -> int:
    """SITL fleet + link emulator + formation service, end to end on loopback."""
    import asyncio

    if args.agents:
        return _demo_agents(args)

    from gcs.demo import DemoOptions, fly
    from gcs.mission import load_mission
    from gcs.web.options import http_companions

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
        autopilot=args.autopilot,
        companions=http_companions(args, out),
    )
    print(
        f"flying {sc.name}: {sc.n} SITL vehicles"
        + (f" ({args.autopilot})" if args.autopilot else "")
        + ",",
        f"link emulator (delays x{args.delay_scale:g}, "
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
        ),
    )
    held: list = []

    def keep(svc) -> None:
        held.append(svc)
        _log_mission_time(svc)

    def on_stop(name: str) -> bool:
        if not held:
            return False
        held[0].request_stop(name)
        return True

    result, emu = None, {}
    try:
        result, emu = asyncio.run(
            _run_until_signalled(lambda: fly(sc, opt, on_service=keep), on_stop)
        )
    except (KeyboardInterrupt, asyncio.CancelledError):
        if held and held[0].stopped_by is None:
            held[0].stopped_by = "SIGINT"
        if not held:
            return 130
    svc = held[0]
    code = _signal_exit_code(svc.stopped_by)
    if result is None:
        result = svc.result()
    result.extra["link_emulator"] = emu
    paths = _write_outputs(result, out, figure=not code)
    s = result.summary()
    print(format_summaries([s], [f"{s['mode']}/{s['projection']} (network)"]))
    print("per-link telemetry measured by the service:")
    print(_link_table(result.extra["links"]))
    print(
        f"report: {paths['summary']}, tlog: {out / 'flight.tlog'}"
        + (f", plots: {paths['figure3']}" if "figure3" in paths else "")
    )
    if svc.stopped_by:
        print(f"stopped by {svc.stopped_by} {svc.when()}")
    return code


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    return lat, lon, alt


async def _run_until_signalled(coro_factory, on_stop, grace: float = 5.0):
    """Run ``coro_factory()``; SIGINT/SIGTERM stop it in every state.

    The first signal calls ``on_stop(signal name)`` (the service commands HOLD, returns
    what it flew and the caller writes the run directory); a second signal, ``grace``
    wall seconds without the run ending, or ``on_stop`` returning False cancels it
    outright.
    """
    import asyncio
    import contextlib
    import signal

    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    hard: list[asyncio.TimerHandle] = []

    def on_signal(sig: signal.Signals) -> None:
        if hard:
            log.warning("%s again: stopping now", sig.name)
            task.cancel()
            return
        log.warning("%s: stopping (HOLD, then exit)", sig.name)
        hard.append(loop.call_later(grace, task.cancel))
        if on_stop(sig.name) is False:  # nothing to stop gracefully yet
            task.cancel()

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, on_signal, sig)
            installed.append(sig)
    try:
        return await coro_factory()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        for h in hard:
            h.cancel()


def _signal_exit_code(stopped_by: str | None) -> int:
    """128 + the signal's number when a signal stopped the run (130 SIGINT, 143 SIGTERM)."""
    import signal

    if stopped_by in ("SIGINT", "SIGTERM"):
        return 128 + int(getattr(signal, stopped_by))
    return 130 if stopped_by else 0


def _log_mission_time(svc) -> None:
    """Prefix every log line with the service's mission time (``T+12.34`` or ``T-``)."""
    from gcs.service.service import MissionTimeFilter

    flt = MissionTimeFilter(svc)
    for handler in logging.getLogger().handlers:
        handler.addFilter(flt)
        handler.setFormatter(
            logging.Formatter("%(asctime)s %(mission_time)s %(levelname)s %(name)s: %(message)s")
        )


def _write_outputs(result, run_dir: Path, *, figure: bool) -> dict:
    """summary.json, details.json, series and (when asked) figure3.png of a run."""
    from gcs.offline.outputs import write_run

    paths = write_run(result, run_dir)
    if figure and result.record_states is not None:
        from gcs.offline.plots import figure3

        paths["figure3"] = figure3(result, run_dir / "figure3.png")
    return paths


def _agents_table(agents: dict) -> str:
    """One line per agent from its last status: mode, ticks, measured in-edge delays."""
    rows = [
        f"{'vehicle':>8} {'mode':>9} {'ticks':>7} {'skipped':>8} {'in-edge delay mean/min s':>26} "
        f"{'refused':>8}  mission"
    ]
    for vid, st in agents.items():
        if not st:
            rows.append(f"{vid:>8} {'(silent)':>9}")
            continue
        edges = [e for e in st.get("edges", []) if e.get("count")]
        delay = " ".join(f"{e['from']}:{e['mean_s']:.2f}/{e['min_s']:.2f}" for e in edges)
        refused = sum(st.get("rejected", {}).values())
        rows.append(
            f"{vid:>8} {st.get('mode', '?'):>9} {st.get('ticks', 0):>7} "
            f"{st.get('overruns', 0):>8} {delay:>26} {refused:>8}  "
            f"{st.get('mission_error') or 'taken'}"
        )
    return "\n".join(rows)


def _print_agents_run(result, run_dir: Path, paths: dict, title: str) -> None:
    print(format_summaries([result.summary()], [title]))
    print("agents (their last status, as the supervisor heard it):")
    print(_agents_table(result.extra["agents"]))
    extra = ", figure3.png" if "figure3" in paths else f"; figure: gcs report {run_dir}"
    print(f"run directory: {run_dir} (summary.json, details.json, flight.tlog{extra})")


def _serve_agents(args) -> int:
    """``gcs serve --agents``: supervise formation agents (gcs.agent.supervisor)."""
    import asyncio

    from fcbase.yamlsource import read_source
    from gcs.agent.agent import agent_clock
    from gcs.agent.supervisor import AgentSupervisor, SupervisorOptions
    from gcs.mission import load_mission_text
    from gcs.service.mqtt import validate_fleet
    from gcs.web.options import http_companions

    if not args.mqtt:
        raise FormationError("--agents needs --mqtt URL: the broker the agents talk through")
    for flag, given in (("--resume", args.resume), ("--lockstep", args.lockstep)):
        if given:
            raise FormationError(f"{flag} does not apply to --agents (the agents fly)")
    if args.vehicles:
        raise FormationError("--vehicles does not apply to --agents (each agent has its link)")
    if not (args.speed > 0 and args.speed < float("inf")):
        raise FormationError("--speed must be a finite number > 0")
    validate_fleet(args.fleet)
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"run directory: {run_dir.resolve()}", flush=True)
    sc = text = None
    if args.mission:
        text = read_source(args.mission)
        sc = load_mission_text(text, args.mission, allow_disconnected=args.allow_disconnected)
    else:
        print(f"no --mission: waiting for an upload (gcs upload ... --fleet {args.fleet})")
    key = None
    if args.supervisor_key:
        from gcs.service.signed import load_private_key

        key = load_private_key(args.supervisor_key)
    agent_keys = {}
    if args.agent_keys:
        from gcs.agent.auth import load_agent_keys

        agent_keys = load_agent_keys(args.agent_keys)
    clock, unix = agent_clock(args.speed)
    sup = AgentSupervisor(
        sc,
        SupervisorOptions(
            mqtt=_mqtt_settings(args, serve=True),
            run_dir=run_dir,
            duration=float("inf") if args.forever else args.duration,
            agents_timeout=args.connect_timeout * args.speed,
            companions=http_companions(args, run_dir),
            requested_speed=args.speed,
            supervisor_key=key,
            agent_keys=agent_keys,
        ),
        clock,
        unix,
        text=text,
    )
    result = None
    try:
        result = asyncio.run(_run_until_signalled(sup.run, sup.request_stop))
    except (KeyboardInterrupt, asyncio.CancelledError):
        if sup.stopped_by is None:
            sup.stopped_by = "SIGINT"
    code = _signal_exit_code(sup.stopped_by)
    result = result if result is not None else sup.result()
    if result is None:
        print("no mission was given: nothing recorded")
        return code
    paths = _write_outputs(result, run_dir, figure=not code)
    _print_agents_run(result, run_dir, paths, "agents")
    if sup.stopped_by:
        print(f"stopped by {sup.stopped_by} {sup.when()} (the agents fly on)")
    return code


def cmd_serve(args) -> int:
    """The formation service daemon against real (or simulated) MAVLink vehicles."""
    import asyncio
    import math

    if args.agents:
        return _serve_agents(args)
    for flag, given in (
        ("--supervisor-key", args.supervisor_key),
        ("--agent-keys", args.agent_keys),
    ):
        if given:
            raise FormationError(f"{flag} applies only to --agents")

    from gcs.mission import load_mission
    from gcs.service.service import DEFAULT_ORIGIN, FormationService, ServiceOptions
    from gcs.web.options import http_companions
    from protocol.clock import ScaledClock, WallClock

    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    default_dir = " (the default; --run-dir DIR to change)" if args.run_dir == RUN_DIR else ""
    print(f"run directory: {run_dir.resolve()}{default_dir}", flush=True)
    from gcs.service.persistence import MISSION_FILE, resume_point

    start = 0.0
    point = resume_point(run_dir) if args.resume else None
    if args.resume and point is None and args.mission:
        print(f"--resume: nothing persisted in {run_dir} yet; flying {args.mission}")
    if args.resume and (point is not None or not args.mission):
        if point is None:
            raise FormationError(f"--resume: no {run_dir / MISSION_FILE} to resume")
        sc = load_mission(point.mission, allow_disconnected=args.allow_disconnected)
        start = point.mission_time_s
        print(f"resuming {sc.name} at mission time {start:.2f} s")
    elif args.mission:
        sc = load_mission(args.mission, allow_disconnected=args.allow_disconnected)
    else:
        raise FormationError("give --mission FILE (or --resume with a run directory)")
    from gcs.service.mqtt import validate_fleet

    validate_fleet(args.fleet)
    mqtt = None
    if args.mqtt:
        mqtt = _mqtt_settings(args, serve=True)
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
        guard_speed_band=not args.no_speed_guard,
        companions=http_companions(args, run_dir),
        **lockstep,
    )
    svc = FormationService(sc, opts, clock)
    _log_mission_time(svc)
    result = None
    try:
        result = asyncio.run(_run_until_signalled(svc.run, svc.request_stop))
    except (KeyboardInterrupt, asyncio.CancelledError):
        if svc.stopped_by is None:
            svc.stopped_by = "SIGINT"
    except FormationError:
        # e.g. vehicles that never became ready: keep what was measured, then report
        _write_outputs(svc.result(), run_dir, figure=False)
        raise
    code = _signal_exit_code(svc.stopped_by)
    if result is None:
        result = svc.result()
    # after a signal, exit promptly: the figure can be drawn later with `gcs report`
    paths = _write_outputs(result, run_dir, figure=not code)
    print(format_summaries([result.summary()], ["network"]))
    extra = ", figure3.png" if "figure3" in paths else f"; figure: gcs report {run_dir}"
    print(f"run directory: {run_dir} ({paths['summary'].name}, details.json, flight.tlog{extra})")
    if svc.stopped_by:
        print(f"stopped by {svc.stopped_by} {svc.when()}")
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

    settings = _mqtt_settings(args)  # a bad fleet name or credential fails before the mission
    try:
        load_mission(args.mission, allow_disconnected=args.allow_disconnected)
    except FormationError as err:
        print(f"rejected locally:\n{err}", file=sys.stderr)
        return 1
    data = Path(args.mission).read_bytes()
    if args.sign_key:
        from gcs.service.signed import load_private_key, sign_upload

        data = sign_upload(data, load_private_key(args.sign_key))
    ack = asyncio.run(upload(data, timeout=args.timeout, settings=settings))
    if ack is None:
        print(
            f"no ack from fleet {args.fleet!r} within {args.timeout:g} s (no daemon serves "
            "this fleet, or the broker's ACL does not let this account publish uploads)",
            file=sys.stderr,
        )
        return 1
    if ack["accepted"]:
        print(f"accepted: {ack['mission']} (fleet {args.fleet})")
        return 0
    print("rejected by the daemon:", file=sys.stderr)
    for e in ack["errors"]:
        print(f"  {e}", file=sys.stderr)
    return 1


EPILOGS = {
    "gcs": """examples:
  python -m gcs check missions/paper-section4.yaml
  python -m gcs compare missions/paper-section4.yaml --out out/compare
  python -m gcs demo --out out/demo
  python -m gcs serve --mission missions/paper-section4.yaml --mqtt mqtt://localhost

python -m gcs COMMAND --help describes each command; missions/README.md the mission format.""",
    "check": """examples:
  python -m gcs check missions/paper-section4.yaml
  python -m gcs check missions/paper-section4.yaml --delay-scale 5""",
    "offline": """examples:
  python -m gcs offline missions/paper-section4.yaml --out out/offline
  python -m gcs offline missions/paper-section4.yaml --out out/paper --mode paper
  python -m gcs offline missions/paper-section4.yaml --out out/harsh --delay-scale 10""",
    "compare": """examples:
  python -m gcs compare missions/paper-section4.yaml --out out/compare
  python -m gcs compare missions/paper-section4.yaml --out out/all --modes corrected paper basic""",
    "serve": """examples:
  python -m vehicle_sim --mission missions/paper-section4.yaml &     # six SITL vehicles
  python -m gcs serve --mission missions/paper-section4.yaml
  python -m gcs serve --mission m.yaml --vehicles udpin://0.0.0.0:14540 udpout://10.0.0.2:14550
  python -m gcs serve --resume --run-dir runs/latest --mqtt mqtt://localhost --fleet demo
  python -m gcs serve --agents --mission m.yaml --mqtt mqtt://localhost --fleet demo""",
    "upload": """example:
  python -m gcs upload missions/paper-reconfigure.yaml --mqtt mqtt://localhost --fleet demo""",
    "report": """example:
  python -m gcs report out/demo/network""",
    "agent": agent_cli.EPILOG,
    "demo": """examples:
  python -m gcs demo --out out/demo                  # the paper's mission, about 3 minutes
  python -m gcs demo --out out/harsh --delay-scale 10 --loss 0.2
  python -m gcs demo --out out/short --duration 30 --speed 1
  python -m gcs demo --agents --out out/agents --mqtt mqtt://127.0.0.1:1883""",
}
"""The examples shown at the end of each command's --help."""


def build_parser() -> argparse.ArgumentParser:
    from gcs.web.options import add_http_args

    p = argparse.ArgumentParser(
        prog="python -m gcs",
        description=textwrap.fill(
            "Formation control of UAV fleets over MAVLink: validate missions, simulate them "
            "offline, fly them with the formation service, upload new ones in flight.",
            79,
        ),
        epilog=EPILOGS["gcs"],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages too")
    sub = p.add_subparsers(
        dest="command", required=True, metavar="COMMAND", help="one of (COMMAND --help for more):"
    )

    def command(name: str, summary: str, description: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name,
            help=summary,
            description=textwrap.fill(description, 79),
            epilog=EPILOGS[name],
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    c = command(
        "check",
        "validate a mission and analyse its graphs and delays",
        "Validate a mission file and report whether each switching cycle's union graph has a "
        "directed spanning tree, its Laplacian eigenvalues, each channel's delay margin, and a "
        "stability verdict (stable, marginal or unstable; exit status 1 when unstable).",
    )
    c.add_argument("mission", help="mission YAML file (format: missions/README.md)")
    _add_allow_disconnected(c)
    c.add_argument(
        "--delay-scale",
        type=float,
        metavar="C",
        help="multiply every delay of the mission by C before the analysis",
    )
    c.add_argument(
        "--uniform-delay",
        type=float,
        metavar="T",
        help="analyse with every delay (the self delay included) constant T seconds",
    )
    c.add_argument(
        "--no-switch", action="store_true", help="analyse the union graph, without switching"
    )
    c.set_defaults(func=cmd_check)

    o = command(
        "offline",
        "simulate a mission offline and write a report",
        "Simulate a mission offline (no network) with a progress bar, print a summary and "
        "write summary.json, details.json, timeseries.csv, series.npz and figure3.png.",
    )
    o.add_argument("mission", help="mission YAML file (format: missions/README.md)")
    o.add_argument("--out", required=True, metavar="DIR", help="directory for the report files")
    _add_law_args(o)
    o.add_argument("--no-progress", action="store_true", help="do not draw the progress bar")
    o.add_argument("--no-plots", action="store_true", help="do not draw figure3.png")
    _add_override_args(o)
    o.set_defaults(func=cmd_offline)

    m = command(
        "compare",
        "simulate a mission offline in several modes, side by side",
        "Simulate a mission offline once per mode, print the summaries side by side and write "
        "each mode's report to DIR/MODE plus comparison.json and comparison.png in DIR.",
    )
    m.add_argument("mission", help="mission YAML file (format: missions/README.md)")
    m.add_argument(
        "--out", required=True, metavar="DIR", help="directory for the reports (one per mode)"
    )
    m.add_argument(
        "--modes",
        nargs="+",
        default=["corrected", "paper"],
        choices=("corrected", "paper", "basic"),
        metavar="MODE",
        help="control laws to fly, of corrected, paper, basic (default: corrected paper)",
    )
    m.add_argument("--no-progress", action="store_true", help="do not draw the progress bars")
    m.add_argument("--no-plots", action="store_true", help="do not draw the figures")
    _add_override_args(m)
    m.set_defaults(func=cmd_compare)
    sv = command(
        "serve",
        "run the formation service against MAVLink vehicles",
        "Fly a mission with real or simulated MAVLink vehicles: connect, engage OFFBOARD, "
        "close the formation loop, command HOLD on SIGINT/SIGTERM. Writes summary.json, "
        f"flight.tlog and figure3.png to the run directory ({RUN_DIR} unless --run-dir).",
    )
    sv.add_argument("--mission", metavar="FILE", help="mission YAML (optional with --resume)")
    sv.add_argument(
        "--resume",
        action="store_true",
        help="fly the mission persisted in --run-dir from where it was",
    )
    sv.add_argument(
        "--mqtt",
        metavar="URL",
        help="MQTT broker for uploads and metrics, mqtt://HOST[:PORT] or mqtts:// (TLS)",
    )
    _add_mqtt_args(sv)
    sv.add_argument(
        "--max-upload-bytes",
        type=int,
        default=None,
        metavar="N",
        help="largest mission upload accepted (default 256 KiB)",
    )
    sv.add_argument(
        "--upload-timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds an upload's validation may take (default 10)",
    )
    sv.add_argument(
        "--upload-keys",
        metavar="DIR",
        help="accept only uploads signed by an Ed25519 public key (*.pub, PEM) in DIR",
    )
    sv.add_argument(
        "--mqtt-telemetry",
        choices=("auto", "vehicle", "fleet", "both"),
        default="auto",
        help="telemetry as a message per vehicle (formation/FLEET/telemetry/SYSID), one "
        "message for the fleet (formation/FLEET/telemetry), or both; auto: per vehicle up "
        "to 100 vehicles, one message above (docs/mqtt.md)",
    )
    _add_allow_disconnected(sv)
    sv.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing key file: sign all, reject unsigned/replayed input",
    )
    sv.add_argument(
        "--vehicles",
        nargs="+",
        metavar="URL",
        help="one udpin://HOST:PORT or udpout://HOST:PORT per vehicle, fleet order, or one "
        "for the whole fleet on that port (demultiplexed by system id) (default: the "
        "mission's fleet.links, else udpin://0.0.0.0:BASE+k-1)",
    )
    sv.add_argument(
        "--base-port",
        type=int,
        default=14540,
        metavar="PORT",
        help="without --vehicles, vehicle k is udpin://0.0.0.0:PORT+k-1 (default: 14540, "
        "PX4 SITL's convention)",
    )
    sv.add_argument(
        "--run-dir",
        default=RUN_DIR,
        metavar="DIR",
        help=f"where summary.json, flight.tlog, figure3.png and the accepted mission go "
        f"(default: {RUN_DIR}, printed at start)",
    )
    _add_law_args(sv)
    sv.add_argument(
        "--origin",
        type=_origin,
        metavar="LAT,LON,ALT",
        help="origin of the common ENU frame (default: PX4 SITL's home)",
    )
    sv.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="mission seconds per wall second, for sped-up simulated fleets (default: 1)",
    )
    sv.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="mission seconds to fly (default: the mission's simulation.duration)",
    )
    sv.add_argument(
        "--forever", action="store_true", help="fly until SIGINT/SIGTERM, ignoring the duration"
    )
    sv.add_argument(
        "--connect-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="give up if a vehicle is not ready (heartbeat, home, position) after S wall "
        "seconds (default: 60)",
    )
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
    sv.add_argument(
        "--no-speed-guard",
        action="store_true",
        help="send the law's speed references even outside the mission's speed band (the "
        "realised speed stays inside it); only for simulated vehicles without a setpoint "
        "clamp (vehicle_sim --param SIM_CLAMP_SP=0), to reproduce the offline simulator",
    )
    sv.add_argument(
        "--agents",
        action="store_true",
        help="supervise formation agents (gcs agent, one per vehicle) instead of flying the "
        "vehicles: give them the mission (--mission or an upload) at one mission time, "
        "record their states; needs --mqtt; commands no vehicle (docs/agents.md)",
    )
    sv.add_argument(
        "--supervisor-key",
        metavar="FILE",
        help="--agents: sign every in-flight switch and cancel with this Ed25519 private key "
        "(PEM, mode 0600); agents given its public key (gcs agent --supervisor-keys DIR) "
        "take only those",
    )
    sv.add_argument(
        "--agent-keys",
        metavar="DIR",
        help="--agents: take a switch ack only when signed by its agent's Ed25519 key, the "
        "public key (PEM) of vehicle ID in DIR/ID.pub (agents started with gcs agent "
        "--agent-key FILE); unsigned, forged or replayed acks are ignored and counted",
    )
    add_http_args(sv)
    sv.set_defaults(func=cmd_serve)

    up = command(
        "upload",
        "upload a mission to a running daemon over MQTT",
        "Validate a mission locally, publish it to a running gcs serve over MQTT and print the "
        "daemon's answer: accepted, or rejected with every error. Exit 1 unless accepted.",
    )
    up.add_argument("mission", help="mission YAML file to upload")
    up.add_argument(
        "--mqtt",
        required=True,
        metavar="URL",
        help="MQTT broker the daemon listens on, mqtt://HOST[:PORT] or mqtts://",
    )
    _add_mqtt_args(up)
    up.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for the daemon's acknowledgement (default: 10)",
    )
    up.add_argument(
        "--sign-key",
        metavar="FILE",
        help="sign the upload with this Ed25519 private key (PEM, mode 600)",
    )
    _add_allow_disconnected(up)
    up.set_defaults(func=cmd_upload)

    rp = command(
        "report",
        "draw the Fig. 3 panels of a run directory",
        "Redraw figure3.png from the series.npz of a run directory (offline, demo or serve).",
    )
    rp.add_argument("run_dir", help="run directory holding series.npz")
    rp.set_defaults(func=cmd_report)

    d = command(
        "demo",
        "fly a mission end to end: SITL fleet, link emulator, service",
        "Fly a mission end to end on loopback UDP: simulated PX4-style vehicles, a link "
        "emulator injecting the mission's delays (and optional loss), and the formation "
        "service. Shows live progress, prints the summary and per-link figures.",
    )
    d.add_argument(
        "--mission",
        default="missions/paper-section4.yaml",
        metavar="FILE",
        help="mission YAML (default: missions/paper-section4.yaml)",
    )
    d.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="directory for summary.json, flight.tlog, the time series and figure3.png",
    )
    _add_law_args(d, projection=False)
    d.add_argument(
        "--delay-scale",
        type=float,
        default=1.0,
        metavar="C",
        help="multiply the emulated link delays by C (default: 1)",
    )
    d.add_argument(
        "--loss",
        type=float,
        default=0.0,
        metavar="P",
        help="drop each packet on every link with probability P (default: 0)",
    )
    d.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="X",
        help="mission seconds per wall second asked for (default: as fast as the machine "
        "allows in lockstep, 3 with --no-lockstep)",
    )
    d.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="mission seconds to fly (default: the mission's simulation.duration)",
    )
    d.add_argument(
        "--vehicle-port",
        type=int,
        default=14540,
        metavar="PORT",
        help="first UDP port of the simulated vehicles (default: 14540)",
    )
    d.add_argument(
        "--gcs-port",
        type=int,
        default=14640,
        metavar="PORT",
        help="first UDP port of the service, behind the link emulator (default: 14640)",
    )
    d.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot", "mixed"),
        help="firmware the simulated vehicles behave as: PX4, ArduPilot (Copter or Plane by "
        "the mission's profile) or mixed (alternating, PX4 first); default: what the "
        "mission's vehicles say (PX4)",
    )
    d.add_argument(
        "--no-lockstep",
        action="store_true",
        help="pace the demo on the wall clock instead of lockstep (every tick must keep up; "
        "results then depend on the machine's load)",
    )
    d.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign every MAVLink frame between the vehicles and the service",
    )
    d.add_argument("--no-progress", action="store_true", help="do not draw the live progress")
    d.add_argument(
        "--agents",
        action="store_true",
        help="fly with one gcs agent process per simulated vehicle through an MQTT broker, "
        "supervised as by gcs serve --agents, instead of the central service",
    )
    d.add_argument(
        "--dt",
        type=float,
        metavar="S",
        help="--agents: the control period flown (default 0.05; the paper's 0.01 needs "
        "about 3 cores for six agents)",
    )
    d.add_argument(
        "--mqtt",
        default="mqtt://127.0.0.1:1883",
        metavar="URL",
        help="--agents: the broker (default mqtt://127.0.0.1:1883)",
    )
    d.add_argument(
        "--fleet",
        default="demo-agents",
        metavar="NAME",
        help="--agents: fleet name in the topics formation/NAME/... (default demo-agents)",
    )
    d.add_argument(
        "--unsigned",
        action="store_true",
        help="--agents: fly without keys (the broker's ACL alone guards the agents' topics); "
        "by default the demo makes the supervisor's and every agent's Ed25519 key in "
        "OUT/keys and signs every message and ack (docs/security.md)",
    )
    add_http_args(d)
    d.set_defaults(func=cmd_demo)
    a = command("agent", "fly one vehicle as a formation agent over MQTT", agent_cli.DESCRIPTION)
    agent_cli.add_arguments(a)
    _add_mqtt_args(a)
    a.set_defaults(func=lambda args: agent_cli.cmd_agent(args, _mqtt_settings(args)))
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
    except OSError as err:  # e.g. a port already in use
        print(f"error: {err}", file=sys.stderr)
        return 1
