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


@pytest.mark.timeout(120)
def test_the_service_loads_its_kernels_before_its_sockets_open(monkeypatch):
    from network_helpers import free_port_block, section4

    from gcs.core import kernels
    from gcs.service import service as service_mod
    from gcs.service.service import FormationService, ServiceOptions
    from protocol import udp
    from protocol.clock import WallClock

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
    real_open = udp.UdpEndpoint.open.__func__

    async def opened(cls, *a, **kw):
        events.append("socket")
        return await real_open(cls, *a, **kw)

    monkeypatch.setattr(udp.UdpEndpoint, "open", classmethod(opened))

    sc = section4()
    port = free_port_block(1)
    sc = replace(sc, vehicle_links=tuple(f"udpin://127.0.0.1:{port}" for _ in range(sc.n)))
    svc = FormationService(sc, ServiceOptions(connect_timeout=0.5), WallClock())
    svc.kernels = kernels.select("numba", sc.n)
    assert svc.kernels.name == numba_kernels.name
    events.clear()  # the service's own tick, built above, is not a warm-up

    with pytest.raises(LinkTimeoutError, match="not ready"):  # nobody answers
        asyncio.run(svc.run())
    assert "socket" in events, events
    first_socket = events.index("socket")
    for name in ("tick", "rx", "setpoints"):
        assert name in events[:first_socket], events
