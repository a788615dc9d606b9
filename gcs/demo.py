"""The end-to-end demo: SITL fleet + link emulator + formation service on loopback UDP.

Everything runs in one asyncio loop on one :class:`SimClock`: the fleet owns the clock (it
advances it step by step), the link emulator keeps its delays in that sim time, and the
service ticks on it.

By default the demo runs in **lockstep** (``DemoOptions.lockstep``): the fleet integrates a
step only once the service's setpoints for it have arrived, and the service ticks only
once the telemetry it needs is in, so the flight is a function of the mission alone:
reproducible run to run, and a loaded machine only makes it slower. It then runs as fast
as the machine allows (``speed`` None or inf) or at most ``speed`` × wall time. With
``lockstep=False`` it is paced at ``speed`` (default 3) × wall time and every tick has to
keep up with the wall clock, as against real vehicles. The three still talk only through
real UDP sockets and MAVLink, exactly as separate processes would; sharing the clock
stands for the common time base (GPS time) the moving-frame correction assumes.

Addressing: vehicle k sends to ``vehicle_port + k − 1`` (the emulator), which forwards to
the service at ``gcs_port + k − 1``. The emulator delays telemetry (downlink) with the
mission's first link delay class and setpoints (uplink) with its self-delay class, both
multiplied by ``delay_scale``, and drops ``loss`` of the packets in each direction.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from gcs.core.result import RunResult
from gcs.core.scenario import Mode, Scenario
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.status import ServiceStatus
from protocol.clock import SimClock
from protocol.linkemu import LinkEmulator
from vehicle_sim.ardupilot import parse_autopilots
from vehicle_sim.engine import FleetConfig, SitlEngine
from vehicle_sim.server import SitlServer

log = logging.getLogger("gcs.demo")


@dataclass(frozen=True)
class DemoOptions:
    mode: Mode | None = None
    delay_scale: float = 1.0
    loss: float = 0.0
    speed: float | None = None
    """Sim seconds per wall second; None: as fast as possible in lockstep, 3 otherwise."""
    lockstep: bool = True
    vehicle_port: int = 14540
    gcs_port: int = 14640
    emulate: bool = True
    outages: dict[int, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    """Per vehicle id: outage windows (sim s) cutting both directions of its link."""
    duration: float | None = None
    progress: bool = True
    run_dir: Path | None = None
    mqtt: object | None = None
    """:class:`gcs.service.mqtt.MqttSettings` for the service's MQTT control plane."""
    signing_key: Path | None = None
    """A key file: the vehicles and the service sign everything (MAVLink 2 signing)."""
    connect_timeout: float = 60.0
    fleet_params: dict[str, float] = field(default_factory=dict)
    """SITL parameters for every vehicle, e.g. ``{"SIM_CLAMP_SP": 0}``: pass setpoints to
    Eq. 5 unclamped, so the fleet is exactly the offline simulator's plant."""
    autopilot: str | None = None
    """Firmware of the simulated vehicles: ``px4``, ``ardupilot``, ``mixed`` (alternating,
    PX4 first); None: what the mission says per vehicle (PX4 by default)."""
    companions: tuple = ()
    """See :attr:`ServiceOptions.companions` (``gcs demo --http``: the live view)."""
    lockstep_hold: bool = True
    """See :attr:`ServiceOptions.lockstep_hold` (off for long emulated delays)."""
    lockstep_timeout: float | None = None
    """Lockstep: longest wall-time wait of the fleet for a step's setpoints (and of the
    service for a tick's telemetry) before going on without them (counted). None:
    :data:`LOCKSTEP_TIMEOUT`, or :data:`LOSSY_LOCKSTEP_TIMEOUT` with emulated loss."""

    @property
    def wait_bound(self) -> float:
        """The lockstep wait bound in force (see :attr:`lockstep_timeout`)."""
        if self.lockstep_timeout is not None:
            return self.lockstep_timeout
        return LOSSY_LOCKSTEP_TIMEOUT if self.emulate and self.loss > 0 else LOCKSTEP_TIMEOUT

    @property
    def pace(self) -> float:
        """The speed the clock is paced at (inf: free-running)."""
        if self.speed is None:
            return math.inf if self.lockstep else 3.0
        return self.speed


LOCKSTEP_TIMEOUT = 5.0
"""The demo's lockstep wait bound, wall s (a stalled disk write on a loaded machine took
more than 1 s: only a real stall should end a wait)."""

LOSSY_LOCKSTEP_TIMEOUT = 0.5
"""The wait bound with emulated packet loss, wall s. There a wait that expires is almost
always not a stall but a deadlock the loss made: more packets lost in a row than the loss
margin covers, so the fleet waits for a setpoint the service cannot compute without the
telemetry the fleet will only send once it steps. Nothing arrives however long one waits;
at 20 % loss such runs lasted 5 s each, 270 s of wall time for 60 s of flight. A wait
that expires spuriously under load only lets that step run uncoupled (counted)."""

_LOSS_MARGIN = 6
"""Lockstep with packet loss: extra steps of lead and horizon, so a tick waits (bounded,
:data:`LOSSY_LOCKSTEP_TIMEOUT`) only when a vehicle's telemetry is lost 7 times in a row
(0.2^7: about one wait per 80,000 vehicle-steps at 20 % loss). With a margin of 2 (3 in a
row, 0.8 %) 20 % loss cost ~700 such waits and 364 s of wall time for 150 s of flight. A
longer loop costs nothing since neighbour reads past the newest sample follow the model
(gcs.core.predict.read_ahead); before that, a margin of 6 no longer converged at 10x the
paper's delays."""


def lockstep_margins(sc: Scenario, opt: DemoOptions) -> tuple[int, int]:
    """(lead, horizon) in steps for a lockstep demo: the emulated uplink and downlink delay
    bounds in steps (zero without the emulator), plus a margin against lost packets."""
    if not opt.emulate:
        return 0, 0
    classes = sc.delay_classes
    down = classes[1] if len(classes) > 1 else classes[sc.self_delay]
    up = classes[sc.self_delay]
    margin = _LOSS_MARGIN if opt.loss > 0 else 0
    lead = math.ceil(up.bound * opt.delay_scale / sc.dt - 1e-9) + margin
    horizon = math.ceil(down.bound * opt.delay_scale / sc.dt - 1e-9) + margin
    return lead, horizon


def emulator_config(sc: Scenario, opt: DemoOptions) -> dict:
    """The link emulator's configuration for a mission (see the module docstring)."""
    classes = sc.delay_classes
    down = classes[1] if len(classes) > 1 else classes[sc.self_delay]
    up = classes[sc.self_delay]
    overrides = {}
    for vid, windows in opt.outages.items():
        k = sc.vehicle_ids.index(vid) + 1
        spec = {"outages": [list(w) for w in windows]}
        overrides[k] = {"downlink": spec, "uplink": spec}
    return {
        "links": sc.n,
        "vehicle_port": opt.vehicle_port,
        "gcs_port": opt.gcs_port,
        "seed": sc.seed,
        "delay_scale": opt.delay_scale,
        "default": {
            "downlink": {"delay": down.as_spec(), "loss": opt.loss},
            "uplink": {"delay": up.as_spec(), "loss": opt.loss},
        },
        "overrides": overrides,
    }


def progress_line(st: ServiceStatus, clock_now: float) -> str:
    """The demo's one-line progress report from a service snapshot."""
    m = st.metrics
    if not st.flying or m is None:
        return f"connecting… t={clock_now:6.2f} s"
    age_txt = " ".join(
        f"{v.sysid}:{1e3 * v.link_age_s:4.0f}" if math.isfinite(v.link_age_s) else f"{v.sysid}:  --"
        for v in st.vehicles
    )
    return (
        f"t={m.t_s:6.1f} s  formation {m.formation_error_m:9.3f} m  "
        f"velocity {m.velocity_error_mps:7.3f} m/s  link age ms {age_txt}"
    )


async def _progress(svc: FormationService, clock: SimClock, every: float) -> None:
    tty = sys.stderr.isatty()
    while True:
        await clock.wall.sleep(every)
        line = progress_line(svc.status(), clock.now())
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)


async def fly(
    sc: Scenario, opt: DemoOptions, probe=None, on_service=None
) -> tuple[RunResult, dict]:
    """Fly ``sc`` end to end; returns the service's RunResult and the emulator stats.

    ``on_service``, if given, is called with the :class:`FormationService` once it
    exists (the CLI keeps it to stop the flight on a signal and to write what was flown).

    ``probe``, if given, is an ``async f(engine, service, clock)`` run beside the flight
    (tests use it to look at the simulated vehicles' true state); it is cancelled when
    the flight ends.
    """
    clock = SimClock(sc.dt, speed=opt.pace)
    fleet_kw: dict = {"params": dict(opt.fleet_params)}
    if opt.autopilot is not None:
        fleet_kw["autopilots"] = parse_autopilots(opt.autopilot, sc.n)
    if opt.signing_key is not None:
        from protocol.signing import load_key

        fleet_kw["signing_key"] = load_key(opt.signing_key)
    engine = SitlEngine(FleetConfig.from_scenario(sc, **fleet_kw), clock, lockstep=opt.lockstep)
    sitl_target = opt.vehicle_port if opt.emulate else opt.gcs_port
    server = SitlServer(engine, target=("127.0.0.1", sitl_target), lockstep_timeout=opt.wait_bound)
    lead, horizon = lockstep_margins(sc, opt)
    svc = FormationService(
        sc,
        ServiceOptions(
            mode=opt.mode,
            base_port=opt.gcs_port,
            run_dir=opt.run_dir,
            duration=opt.duration,
            mqtt=opt.mqtt,
            signing_key=opt.signing_key,
            connect_timeout=opt.connect_timeout,
            lockstep=opt.lockstep,
            lockstep_lead=lead,
            lockstep_horizon=horizon,
            lockstep_timeout=opt.wait_bound,
            lockstep_hold=opt.lockstep_hold,
            companions=opt.companions,
            # a lost setpoint leaves the previous one in force for a second step
            timing_robust=True if opt.emulate and opt.loss > 0 else None,
            requested_speed=opt.pace,
            # a fleet without its setpoint clamp is the offline plant: the service's guard
            # then passes the law's out-of-band speed references too (ServiceOptions)
            guard_speed_band=bool(opt.fleet_params.get("SIM_CLAMP_SP", 1)),
        ),
        clock,
    )
    if on_service is not None:
        on_service(svc)
    emu = LinkEmulator(emulator_config(sc, opt), clock=clock, epoch=0.0) if opt.emulate else None
    async with contextlib.AsyncExitStack() as stack:
        if emu is not None:
            await stack.enter_async_context(emu)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(server.run(), name="sitl")
            side = []
            if opt.progress:
                side.append(tg.create_task(_progress(svc, clock, 1.0), name="progress"))
            if probe is not None:
                side.append(tg.create_task(probe(engine, svc, clock), name="probe"))
            try:
                result = await svc.run()
            finally:
                server.stop()
                for task in side:
                    task.cancel()
        emu_stats = emu.stats().as_dict() if emu is not None else {}
    st = server.stats()
    result.extra["fleet_lockstep_timeouts"] = st.lockstep_timeouts
    result.extra["fleet_lockstep_late_setpoints"] = st.lockstep_late
    if opt.progress:
        print(file=sys.stderr)
    return result, emu_stats
