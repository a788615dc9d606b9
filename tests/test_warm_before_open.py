"""The service loads its compiled kernels before its sockets open (issue 12, session 17).

Loading numba's kernels is one synchronous call of a second or more (tens of seconds
where the cache is stale and they compile). Made with the links open, it left the
fleet's telemetry unread in the socket buffers: the first flight of a bench process
dropped thousands of datagrams at 200 vehicles, and at 1000 half the vehicles' position
watchdogs fired before the backlog was read. Checked by the order of what a service's
:meth:`~gcs.service.service.FormationService.run` does (no timing): every kernel
warm-up (the control tick's throwaway step, the receive path's, the setpoints') comes
before the first socket is bound, also when no vehicle ever answers."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import pytest

from fcbase.errors import LinkTimeoutError


def _count_opens(monkeypatch, seen: list) -> None:
    """Every UdpEndpoint.open call appends "socket" to ``seen`` (then opens as always)."""
    from protocol import udp

    real_open = udp.UdpEndpoint.open.__func__

    async def opened(cls, *a, **kw):
        seen.append("socket")
        return await real_open(cls, *a, **kw)

    monkeypatch.setattr(udp.UdpEndpoint, "open", classmethod(opened))


def _service_nobody_answers():
    """The paper's mission with every vehicle on one loopback port nobody sends from."""
    from network_helpers import free_port_block, section4

    from gcs.service.service import FormationService, ServiceOptions
    from protocol.clock import WallClock

    sc = section4()
    port = free_port_block(1)
    sc = replace(sc, vehicle_links=tuple(f"udpin://127.0.0.1:{port}" for _ in range(sc.n)))
    return FormationService(sc, ServiceOptions(connect_timeout=0.5), WallClock())


@pytest.mark.timeout(120)
def test_the_service_loads_its_kernels_before_its_sockets_open(monkeypatch):
    from gcs.core import kernels
    from gcs.service import service as service_mod

    try:
        numba_kernels = kernels.select("numba")
    except ValueError:
        pytest.skip("numba does not import")
    from gcs.service import rxjit
    from protocol import encodejit

    events: list[str] = []

    def spy(name, real):
        def call(*a, **kw):
            events.append(name)
            return real(*a, **kw)

        return call

    monkeypatch.setattr(rxjit, "warm", spy("rx", rxjit.warm))
    monkeypatch.setattr(encodejit, "warm", spy("setpoints", encodejit.warm))
    monkeypatch.setattr(service_mod, "ControlTick", spy("tick", service_mod.ControlTick))
    _count_opens(monkeypatch, events)
    svc = _service_nobody_answers()
    svc.kernels = kernels.select("numba", svc.scenario.n)
    assert svc.kernels.name == numba_kernels.name
    events.clear()  # the service's own tick, built above, is not a warm-up

    with pytest.raises(LinkTimeoutError, match="not ready"):  # nobody answers
        asyncio.run(svc.run())
    assert "socket" in events, events
    first_socket = events.index("socket")
    for name in ("tick", "rx", "setpoints"):
        assert name in events[:first_socket], events


@pytest.mark.timeout(120)
def test_a_stop_during_the_warm_up_ends_the_run_at_once_with_no_socket_opened(monkeypatch):
    """A first run's warm-up compiles for minutes: the run answers a stop request made
    meanwhile without waiting for it (gcs.service.offloop), and opens no socket."""
    import threading
    import time

    from gcs.service.service import FormationService

    release, entered = threading.Event(), threading.Event()

    def compiling(self):
        entered.set()
        release.wait(60)

    monkeypatch.setattr(FormationService, "warm_kernels", compiling)
    opened: list[str] = []
    _count_opens(monkeypatch, opened)
    svc = _service_nobody_answers()

    async def main():
        run = asyncio.create_task(svc.run())
        await asyncio.to_thread(entered.wait, 30)
        t0 = time.monotonic()
        svc.request_stop("SIGTERM")
        result = await asyncio.wait_for(run, 30)
        return result, time.monotonic() - t0

    try:
        result, took = asyncio.run(main())
    finally:
        release.set()
    assert took < 10.0
    assert opened == []
    assert svc.stopped_by == "SIGTERM"
    assert result.extra["stopped_by"] == "SIGTERM" and result.extra["control_ticks"] == 0
    assert result.extra["links"] == []


def _rx_kernels_a_flight_loads() -> None:
    """In this (fresh) process: the receive path's kernels after :func:`rxjit.warm`, then
    after honest, hostile, packed and mixed batches through the compiled batched path;
    prints the signatures the batches added (JSON)."""
    import itertools
    import json

    import numba
    import numpy as np
    from test_rxbatch import _batches, _Clock, _Fleet, _hostile_packed, _mixed_batches

    from gcs.service import rxjit

    def loaded() -> dict[str, set[str]]:
        return {
            k: set(map(str, f.signatures))
            for k, f in vars(rxjit).items()
            if isinstance(f, numba.core.registry.CPUDispatcher)
        }

    rxjit.warm()
    warm = loaded()
    n = 5
    for seed, hostile in ((1, False), (2, True), (3, True)):
        clock = _Clock()
        f = _Fleet(n, clock, batched=True, jit=rxjit)
        rng = np.random.default_rng(seed)
        turn = itertools.count()
        for batch, dt in _batches(seed, n, hostile):
            for part in (batch, _hostile_packed(batch, rng, n, turn)):
                clock.t += dt
                f.receive(part)
    homed = [k % 2 == 0 for k in range(n)]
    clock = _Clock()
    f = _Fleet(n, clock, batched=True, homed=homed, jit=rxjit)
    batches, _ = _mixed_batches(4, n, (f.links,), homed)
    for batch, dt in batches:
        clock.t += dt
        f.receive(batch)
    after = loaded()
    new = {k: sorted(v - warm.get(k, set())) for k, v in after.items()}
    print(json.dumps({"kernels": len(after), "new": {k: v for k, v in new.items() if v}}))


@pytest.mark.timeout(300)
def test_the_receive_paths_warm_up_loads_every_kernel_a_flight_calls():
    """After :func:`gcs.service.rxjit.warm` the batched path loads no machine code of its
    own (a kernel warmed on other array layouts than a flight's is compiled, or loaded
    from the cache, at the first batch: with the sockets open). In a fresh process: numba
    loads a signature once per process, another test's calls would hide a missing one."""
    import json
    import subprocess
    import sys

    from agent_helpers import env

    pytest.importorskip("numba")
    code = "import test_warm_before_open as t; t._rx_kernels_a_flight_loads()"
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=env(),
        capture_output=True,
        text=True,
        timeout=280,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["kernels"] >= 9
    assert got["new"] == {}, got["new"]
