"""The live view over plain HTTP (no browser): auth, uploads, the event stream, bounds.

A real :class:`FormationService` (not flying, or flying a demo in-process) behind a real
aiohttp server on a loopback port, talked to with aiohttp's client. The browser test is
tests/test_web_browser.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import socket
import stat
import time

import aiohttp
import pytest
from network_helpers import MISSIONS, free_port_block, near_formation, section4

from fcbase.errors import ConfigError
from gcs.demo import DemoOptions, fly
from gcs.service.recorder import MetricSample
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.status import EdgeDelay, ServiceStatus, VehicleHealth
from gcs.web.auth import TOKEN_ENV, bearer_ok, resolve_token
from gcs.web.frames import (
    FRAME_BYTES_BOUND,
    MAX_EDGES,
    MAX_EVENTS,
    MAX_LINK_ROWS,
    MAX_VEHICLES,
    ErrorHistory,
    EventLog,
    frame,
)
from gcs.web.server import WebSettings, WebView, parse_http
from protocol.clock import WallClock

TOKEN = "correct-horse-battery-staple-42"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BAD_MISSION = (
    (MISSIONS / "paper-section4.yaml")
    .read_text()
    .replace("gains: {k1: 0.6", "gains: {k1: -0.6")
    .replace("  speed: 50\n", "  speed: fast\n")
)


def grounded_service() -> FormationService:
    """A real service for the paper's mission that has not started (no sockets yet)."""
    base = free_port_block(6)
    return FormationService(section4(), ServiceOptions(base_port=base), WallClock())


@contextlib.asynccontextmanager
async def serving(svc, **kw):
    """``WebView`` of ``svc`` on a free loopback port; yields (view, base URL)."""
    view = WebView(WebSettings("127.0.0.1", 0, TOKEN, **kw), svc)
    task = asyncio.create_task(view.run(), name="http")
    try:
        for _ in range(400):
            if view.port is not None and view.frames:
                break
            if task.done():
                task.result()
            await asyncio.sleep(0.025)
        yield view, f"http://127.0.0.1:{view.port}"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def post(session, url, data=None, headers=None):
    async with session.post(url, data=data, headers=headers or {}) as r:
        return r.status, await r.json(), r.headers


def test_actions_without_the_operator_token_are_refused_and_change_nothing():
    svc = grounded_service()

    async def go():
        async with serving(svc) as (_, url), aiohttp.ClientSession() as s:
            out = []
            for headers in (
                {},
                {"Authorization": "Bearer wrong-token-of-some-length"},
                {"Authorization": f"Basic {TOKEN}"},
                {"Authorization": f"Bearer {TOKEN}x"},
                {"Authorization": f"Bearer {TOKEN[:-1]}"},
            ):
                for path in ("/api/hold", "/api/resume", "/api/mission?name=m.yaml"):
                    status, body, hdr = await post(s, url + path, b"name: x\n", headers)
                    out.append((status, body["error"], hdr.get("WWW-Authenticate")))
            return out

    out = asyncio.run(go())
    assert {o[0] for o in out} == {401}
    assert all("operator token required" in o[1] for o in out)
    assert all(o[2] == 'Bearer realm="gcs"' for o in out)
    assert not svc.held
    assert svc.switch.take() is None  # no upload reached the service


def test_uploads_are_checked_with_errors_in_file_line_key_path_form():
    svc = grounded_service()

    async def go():
        async with serving(svc, max_upload_bytes=20_000) as (view, url):
            async with aiohttp.ClientSession() as s:
                bad = await post(s, f"{url}/api/mission?name=bad.yaml", BAD_MISSION, AUTH)
                big = await post(s, f"{url}/api/mission?name=big.yaml", b"#" * 20_001, AUTH)
                binary = await post(s, f"{url}/api/mission?name=b.yaml", b"name: \xff\n", AUTH)
                name = await post(s, f"{url}/api/mission?name=../etc/passwd", b"x: 1\n", AUTH)
            return bad, big, binary, name, dict(view.intake.uploads), list(view.events.items)

    bad, big, binary, name, counts, events = asyncio.run(go())
    assert bad[0] == 422 and not bad[1]["accepted"] and bad[1]["reason"] == "invalid"
    errors = bad[1]["errors"]
    speed_error = "bad.yaml:27: reference.speed: expected a speed"
    assert any(e.startswith(speed_error) for e in errors), errors
    assert any(e.startswith("bad.yaml:31: gains.k1: must be >= 0.001") for e in errors)
    assert big[0] == 413 and big[1]["reason"] == "too_large"
    assert "at most 20000 are accepted" in big[1]["errors"][0]
    assert binary[0] == 422 and binary[1]["reason"] == "not_utf8"
    assert binary[1]["errors"] == [
        "b.yaml:1: (file): the upload is not UTF-8 text (byte 0xff at offset 6)"
    ]
    assert name[0] == 400 and "1-64 of" in name[1]["error"]
    assert counts == {"invalid": 1, "too_large": 1, "not_utf8": 1}
    assert [e["text"] for e in events if e["kind"] == "upload"] == [
        "bad.yaml refused (invalid)",
        "big.yaml refused: too large",
        "b.yaml refused (not_utf8)",
    ]
    assert svc.switch.take() is None


def test_hold_before_takeover_is_refused_with_a_reason_and_bad_requests_get_4xx():
    svc = grounded_service()

    async def go():
        async with serving(svc) as (_, url), aiohttp.ClientSession() as s:
            hold = await post(s, url + "/api/hold", None, AUTH)
            resume = await post(s, url + "/api/resume", None, AUTH)
            async with s.get(url + "/api/hold") as r:
                get_hold = r.status
            async with s.get(url + "/static/../service.py") as r:
                traversal = r.status
            async with s.get(url + "/static/secret.txt") as r:
                unknown = r.status
            async with s.get(url + "/nowhere") as r:
                nowhere = r.status
            return hold, resume, get_hold, traversal, unknown, nowhere

    hold, resume, get_hold, traversal, unknown, nowhere = asyncio.run(go())
    assert hold[0] == 409 and "not flying yet" in hold[1]["error"]
    assert resume[0] == 409 and "no operator HOLD" in resume[1]["error"]
    assert get_hold == 405
    assert traversal == 404 and unknown == 404 and nowhere == 404
    assert not svc.held


def test_the_page_ships_in_the_package_and_loads_nothing_from_elsewhere():
    svc = grounded_service()

    async def go():
        async with serving(svc) as (_, url), aiohttp.ClientSession() as s:
            got = {}
            for path in ("/", "/static/app.js", "/static/style.css"):
                async with s.get(url + path) as r:
                    got[path] = (r.status, r.headers, await r.text())
            return got

    got = asyncio.run(go())
    for status, headers, text in got.values():
        assert status == 200
        assert headers["Content-Security-Policy"].startswith("default-src 'self'")
        assert "http://" not in text and "https://" not in text  # no CDN: works offline
    assert got["/"][1]["Content-Type"].startswith("text/html")
    assert '<script src="/static/app.js"' in got["/"][2]
    assert got["/static/app.js"][1]["Content-Type"].startswith("text/javascript")


def test_the_stream_sends_hello_then_frames_of_the_documented_shape():
    svc = grounded_service()

    async def go():
        async with serving(svc, hz=20) as (_, url), aiohttp.ClientSession() as s:
            events = []
            async with s.get(url + "/api/stream") as r:
                assert r.headers["Content-Type"] == "text/event-stream"
                kind = None
                while len(events) < 4:
                    line = (await asyncio.wait_for(r.content.readline(), 10)).decode().rstrip("\n")
                    if line.startswith("event: "):
                        kind = line[7:]
                    elif line.startswith("data: "):
                        events.append((kind, json.loads(line[6:])))
            async with s.get(url + "/api/status") as r:
                status = await r.json()
            return events, status

    events, status = asyncio.run(go())
    assert events[0][0] == "hello"
    assert events[0][1]["convergence_m"] == 0.5 and events[0][1]["history"] == []
    assert [k for k, _ in events[1:]] == ["frame"] * 3
    f = events[-1][1]
    assert f["mission"] == "paper-section4" and f["n"] == 6 and f["flying"] is False
    assert {
        "mission_time_s", "phase_index", "topology", "hold", "vehicles", "leader", "edges",
        "links", "stale_links", "modes", "metrics", "refused", "events", "skipped_ticks",
    } <= set(f)  # fmt: skip
    # not heard yet: ids in fleet order, no position, every link stale
    assert [v[0] for v in f["vehicles"]] == [1, 2, 3, 4, 5, 6]
    assert all(v[3] is None for v in f["vehicles"])
    assert f["modes"] == {"unknown": 6} and f["stale_links"] == 6
    assert status.keys() == f.keys()


def big_status(n: int = 1000, edges_per_vehicle: int = 6) -> ServiceStatus:
    """A snapshot of a 1000-vehicle flight: every field filled, a tenth of the links old."""
    vehicles = tuple(
        VehicleHealth(
            sysid=k + 1,
            alive=k % 25 != 3,
            sample_time_s=99.9,
            position_m=(1234.5678 + k, -987.654321 * k / n, 300.123456),
            velocity_mps=(49.87654, 0.123456, -0.5),
            link_age_s=0.9 if k % 10 == 0 else 0.04,
            loss_fraction=0.012345,
            rejected=k % 3,
            reboots=0,
            mode="OFFBOARD" if k % 7 else "HOLD",
        )
        for k in range(n)
    )
    edges = tuple(
        EdgeDelay(1 + (k + d) % n, 1 + k, 0.0700001)
        for k in range(n)
        for d in range(1, edges_per_vehicle + 1)
    )
    return ServiceStatus(
        now_s=100.0,
        mission="swarm-1000",
        flying=True,
        mission_time_s=98.7654,
        phase_index=1,
        topology="ring",
        vehicles=vehicles,
        metrics=MetricSample(98.5, 0.1234567, 0.0123, 0.5),
        edges=edges,
        telemetry_rejected=(("speed", 12), ("jump", 3)),
        setpoints_guarded=7,
        control_ticks=9876,
        skipped_ticks=2,
        stopped_by=None,
        leader_m=(5000.0, 20.0, 300.0),
        targets_m=tuple((5000.0 + k, 20.0 - k, 300.0) for k in range(n)),
        events=tuple({"t": k / 8, "event": "link", "vehicle": k, "alive": 1} for k in range(64)),
        events_total=500,
        offboard_losses=3,
    )  # fmt: skip


def test_a_1000_vehicle_frame_is_decimated_to_a_bound_and_counts_the_whole_fleet():
    st = big_status()
    log = EventLog()
    log.observe(st)
    t0 = time.perf_counter()
    f = frame(st, list(log.items), {"uploads_refused_http": 4})
    text = json.dumps(f, allow_nan=False, separators=(",", ":"))
    took = time.perf_counter() - t0
    print(f"1000-vehicle frame: {len(text)} bytes, built and encoded in {1e3 * took:.1f} ms")
    assert len(text) < FRAME_BYTES_BOUND
    assert len(f["vehicles"]) <= MAX_VEHICLES and f["stride"] == 3
    assert [v[0] for v in f["vehicles"][:3]] == [1, 4, 7]
    assert f["edges_total"] == 6000 and 0 < len(f["edges"]) <= MAX_EDGES
    shown = {v[0] for v in f["vehicles"]}
    assert all(e[0] in shown and e[1] in shown for e in f["edges"])
    assert len(f["links"]) == MAX_LINK_ROWS
    # the worst links first: stale ones, the oldest first
    assert f["links"][0][5] == 1 and f["links"][0][1] == 900.0
    assert f["stale_links"] == 100 + 40  # old (every 10th) or out of the neighbour sets
    assert sum(f["modes"].values()) == 1000 and f["modes"]["HOLD"] == 143
    assert f["online"] == 960
    assert len(f["events"]) <= MAX_EVENTS
    assert f["refused"] == {
        "speed": 12,
        "jump": 3,
        "setpoints_guarded": 7,
        "uploads_refused_http": 4,
    }
    assert f["vehicles"][0][3:8] == [1234.57, -0.0, 300.12, 49.88, 0.12]
    # a link's delay is the injected τ or the telemetry's age, whichever is older
    assert {e[2] for e in f["edges"] if (e[0] - 1) % 10 == 0} == {900.0}
    assert {e[2] for e in f["edges"] if (e[0] - 1) % 10 != 0} == {70.0}


def test_the_error_history_stays_bounded_and_covers_the_whole_flight():
    h = ErrorHistory(capacity=100)
    for k in range(10_000):
        h.add([0.1 * k, 1.0, 0.1, 0.01])
    h.add([5.0, 9.0, 9.0, 9.0])  # not newer: ignored
    h.add(None)
    assert 50 <= len(h.points) <= 100
    assert h.points[0][0] == 0.0 and h.points[-1][0] > 990
    times = [p[0] for p in h.points]
    assert times == sorted(times)


def test_the_event_log_takes_each_service_event_once_and_notes_changes():
    def st(total: int, **kw) -> ServiceStatus:
        base = big_status(n=4, edges_per_vehicle=1)
        events = tuple(
            {"t": float(k), "event": "link", "vehicle": k % 4 + 1, "alive": bool(k % 2)}
            for k in range(max(0, total - 64), total)
        )
        fields = {**base.__dict__, "events": events, "events_total": total, **kw}
        return ServiceStatus(**fields)

    log = EventLog(keep=1000)
    log.observe(st(3))
    log.observe(st(3))
    assert [e["text"] for e in log.items] == [
        "vehicle 1 lost: neighbour sets changed",
        "vehicle 2 rejoined: neighbour sets changed",
        "vehicle 3 lost: neighbour sets changed",
    ]
    log.observe(st(200, mission="reconfigure", phase_index=2, offboard_losses=5))
    items = list(log.items)
    # the changes first, then the 64 newest service events (136 passed unseen), each once
    assert [e["kind"] for e in items[3:6]] == ["mission", "topology", "failsafe"]
    assert items[5]["text"] == "2 vehicle(s) left OFFBOARD (failsafe)"
    assert len(items) == 3 + 3 + 64
    assert items[-1]["text"].startswith("vehicle 4 rejoined")
    log.observe(st(200, mission="reconfigure", phase_index=2, offboard_losses=5))
    assert len(log.items) == 3 + 3 + 64  # nothing new


def test_the_operator_token_comes_from_a_file_the_environment_or_is_made(tmp_path, caplog):
    f = tmp_path / "token"
    f.write_text(TOKEN + "\n")
    f.chmod(0o644)
    assert resolve_token(f, tmp_path, env={}) == (TOKEN, str(f))
    assert "readable by others" in caplog.text
    assert resolve_token(None, tmp_path, env={TOKEN_ENV: TOKEN}) == (TOKEN, f"${TOKEN_ENV}")
    made, where = resolve_token(None, tmp_path / "run", env={})
    assert len(made) >= 32 and where == str(tmp_path / "run" / "http-token")
    assert (tmp_path / "run" / "http-token").read_text() == made + "\n"
    assert stat.S_IMODE(os.stat(where).st_mode) == 0o600
    with pytest.raises(ConfigError, match="at least 16 characters"):
        resolve_token(None, tmp_path, env={TOKEN_ENV: "short"})
    with pytest.raises(ConfigError, match="cannot read"):
        resolve_token(tmp_path / "missing", tmp_path, env={})
    assert bearer_ok(f"Bearer {TOKEN}", TOKEN)
    assert not bearer_ok(None, TOKEN) and not bearer_ok(TOKEN, TOKEN)
    assert not bearer_ok("Bearer \udcff", TOKEN)


def test_http_addresses_are_checked():
    assert parse_http("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_http("[::1]:80") == ("::1", 80)
    for bad in ("8765", "host:", ":80", "host:port", "h:70000"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_http(bad)
    with pytest.raises(ConfigError):
        WebSettings("127.0.0.1", 0, TOKEN, hz=0)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_operator_hold_in_flight_holds_every_vehicle_and_resume_reengages_them():
    """A demo flight in lockstep with the live view as a companion task: HOLD over HTTP
    puts every simulated vehicle into HOLD (their own state), resume brings them back to
    OFFBOARD, and the flight then ends normally."""
    sc = near_formation(section4())
    base = free_port_block(2 * sc.n)
    views: list[WebView] = []

    def companion(svc):
        views.append(WebView(WebSettings("127.0.0.1", 0, TOKEN, hz=10), svc))
        return views[0].run()

    seen: dict = {}

    async def probe(engine, svc, clock):
        from vehicle_sim.modes import Mode

        while svc.mission_time() is None or svc.mission_time() < 1.0 or not views[0].port:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        url = f"http://127.0.0.1:{views[0].port}"
        async with aiohttp.ClientSession() as s:
            seen["refused"] = (await post(s, url + "/api/hold"))[0]
            seen["modes_after_refused"] = {Mode(int(m)).name for m in engine.fleet.mode}
            seen["hold"] = await post(s, url + "/api/hold", None, AUTH)
            for _ in range(200):
                if all(m == Mode.HOLD for m in engine.fleet.mode):
                    break
                await asyncio.sleep(0.05)
            seen["modes_held"] = [Mode(int(m)).name for m in engine.fleet.mode]
            t_held = svc.mission_time()
            while svc.mission_time() < t_held + 2.5:  # noqa: ASYNC110 (heartbeats at 1 Hz)
                await asyncio.sleep(0.05)
            seen["still_held"] = [Mode(int(m)).name for m in engine.fleet.mode]
            async with s.get(url + "/api/status") as r:
                seen["frame"] = await r.json()
            seen["resume"] = await post(s, url + "/api/resume", None, AUTH)
            for _ in range(400):
                if all(m == Mode.OFFBOARD for m in engine.fleet.mode):
                    break
                await asyncio.sleep(0.05)
            seen["modes_resumed"] = [Mode(int(m)).name for m in engine.fleet.mode]

    opt = DemoOptions(
        vehicle_port=base,
        gcs_port=base + sc.n,
        progress=False,
        duration=8.0,
        companions=(("http", companion),),
    )
    result, _ = asyncio.run(fly(sc, opt, probe))
    assert seen["refused"] == 401
    assert seen["modes_after_refused"] == {"OFFBOARD"}
    assert seen["hold"][0] == 200 and seen["hold"][1]["hold"] is True
    assert seen["modes_held"] == ["HOLD"] * 6
    assert seen["still_held"] == ["HOLD"] * 6  # not re-engaged while held
    assert seen["frame"]["hold"] is True and seen["frame"]["modes"] == {"HOLD": 6}
    assert seen["resume"][0] == 200
    assert seen["modes_resumed"] == ["OFFBOARD"] * 6
    assert result.extra["offboard_losses"] == 0  # an operator's HOLD is not a failsafe
    kinds = [e["event"] for e in result.extra["events"]]
    assert kinds.count("operator-hold") == 1 and kinds.count("operator-resume") == 1
    assert math.isfinite(result.summary()["formation_error_m"])


def test_a_taken_port_is_logged_and_the_view_ends_without_ending_the_flight(caplog):
    """`make demo` asks for 127.0.0.1:8765: if another program holds it, the view says so
    and ends on its own; its task returning does not cancel the service's TaskGroup."""
    svc = grounded_service()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        view = WebView(WebSettings("127.0.0.1", port, TOKEN), svc)

        async def go():
            await asyncio.wait_for(view.run(), 10)

        with caplog.at_level(logging.ERROR, logger="gcs.web"):
            asyncio.run(go())
    assert view.port is None and "cannot listen on 127.0.0.1:" in view.bind_error
    assert "flying without it" in caplog.text
