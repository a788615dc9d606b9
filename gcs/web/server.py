"""The HTTP server of the live view (aiohttp), run as a task of the service.

Routes (JSON unless said; docs/web.md):

* ``GET /`` the page; ``GET /static/{app.js,style.css}`` its script and style.
* ``GET /api/status``: one frame (:func:`gcs.web.frames.frame`).
* ``GET /api/stream``: server-sent events: ``hello`` once (the error history, the
  convergence line, limits), then ``frame`` at ``hz`` (wall) while connected. A slow
  client misses frames, it never queues them (each client holds at most 2).
* ``POST /api/mission?name=FILE.yaml`` (body: the mission YAML, at most
  ``max_upload_bytes``): 200 with the ack if accepted, 422 with its ``errors``
  (``FILE.yaml:line: key.path: message``) if not, 413 if too large.
* ``POST /api/hold``: HOLD every vehicle (409 before takeover); ``POST /api/resume``.

Actions need ``Authorization: Bearer <token>`` (401 otherwise; :mod:`gcs.web.auth`);
bad requests get a 4xx with ``{"error": ...}``. A handler that fails answers 500 and
is logged; nothing a client sends reaches the control loop other than through
:meth:`FormationService.operator_hold` / ``operator_resume`` / the mission intake.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from dataclasses import dataclass, field
from importlib import resources

from aiohttp import web

from fcbase.errors import ConfigError
from gcs.service.intake import MissionIntake
from gcs.web.auth import bearer_ok
from gcs.web.frames import CONVERGED_M, ErrorHistory, EventLog, frame

log = logging.getLogger("gcs.web")

DEFAULT_MAX_UPLOAD_BYTES = 256 * 1024
MAX_CLIENTS = 16
"""Open event streams at once; more get 503."""
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_STATIC = {
    "index.html": "text/html",
    "app.js": "text/javascript",
    "style.css": "text/css",
}
_HEADERS = {
    # the page works offline: everything from this server, nothing inline or remote
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


def parse_http(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) of ``--http``."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"--http {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
    return host, int(port)


@dataclass(frozen=True)
class WebSettings:
    host: str
    port: int
    token: str = field(repr=False)
    hz: float = 4.0
    """Frames per wall second sent to each page."""
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES
    upload_timeout: float = 10.0
    allow_disconnected: bool = False
    upload_keys: tuple[bytes, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        if not 0 < self.hz <= 30 or self.max_upload_bytes <= 0:
            raise ConfigError("the live view's rate must be in (0, 30] Hz, its upload cap > 0")

    def companion(self) -> tuple[str, object]:
        """The (name, factory) of :attr:`ServiceOptions.companions` running this view."""
        return ("http", lambda svc: WebView(self, svc).run())


def _error(status: int, message: str, **extra) -> web.Response:
    return web.json_response({"error": message, **extra}, status=status)


class WebView:
    """The live view of ``service`` (a :class:`gcs.service.service.FormationService`).
    ``run()`` serves until cancelled; ``sleep`` (wall seconds) paces the frames."""

    def __init__(self, settings: WebSettings, service, *, sleep=asyncio.sleep) -> None:
        self.s = settings
        self.svc = service
        self._sleep = sleep
        # the service's own intake kind (the agents' supervisor's waits for their acks)
        intake_class = getattr(service, "intake_class", MissionIntake)
        self.intake = intake_class.from_settings(service, settings, via="HTTP")
        self.history = ErrorHistory()
        self.events = EventLog()
        self.latest: str | None = None
        self.frames = 0
        self.port: int | None = None
        self.bind_error: str | None = None
        """Why the view could not listen (it then ends; the service flies on)."""
        self._clients: set[asyncio.Queue[str]] = set()
        self._closing = asyncio.Event()
        self._action = asyncio.Lock()
        self._failures = 0
        pkg = resources.files("gcs.web") / "static"
        self._static = {name: (pkg / name).read_bytes() for name in _STATIC}
        self.app = self._make_app()

    @property
    def url(self) -> str:
        host = f"[{self.s.host}]" if ":" in self.s.host else self.s.host
        return f"http://{host}:{self.port if self.port is not None else self.s.port}/"

    # -- the server ----------------------------------------------------------------------
    def _make_app(self) -> web.Application:
        @web.middleware
        async def headers(request: web.Request, handler):
            try:
                resp = await handler(request)
            except web.HTTPException as exc:  # aiohttp's own 404, 405, 413
                resp = web.Response(status=exc.status, text=exc.text, headers=exc.headers)
            except (asyncio.CancelledError, ConnectionError):
                raise
            except Exception:
                log.exception("live view: %s %s failed", request.method, request.path)
                resp = _error(500, "internal error (logged by the daemon)")
            if not resp.prepared:
                resp.headers.update(_HEADERS)
                if request.path.startswith("/api/"):
                    resp.headers["Cache-Control"] = "no-store"
            return resp

        # the body cap is checked by the upload handler itself (a clear 413 with the cap)
        app = web.Application(middlewares=[headers], client_max_size=self.s.max_upload_bytes + 1)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._asset)
        app.router.add_get("/api/status", self._status)
        app.router.add_get("/api/stream", self._stream)
        app.router.add_post("/api/mission", self._upload)
        app.router.add_post("/api/hold", self._hold)
        app.router.add_post("/api/resume", self._resume)
        return app

    async def run(self) -> None:
        runner = web.AppRunner(
            self.app, handle_signals=False, access_log=None, shutdown_timeout=0.2
        )
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.s.host, self.s.port)
            try:
                await site.start()
            except OSError as exc:  # port taken, address not ours: the flight goes on
                self.bind_error = f"cannot listen on {self.s.host}:{self.s.port}: {exc.strerror}"
                log.error("live view: %s; flying without it", self.bind_error)
                return
            sockets = getattr(site._server, "sockets", None) or ()
            if sockets:
                self.port = sockets[0].getsockname()[1]
            log.info("live view: %s", self.url)
            await asyncio.to_thread(self.intake.start)
            await self._produce()
        finally:
            self._closing.set()
            await _bounded(runner.cleanup(), 1.0)
            self.intake.close()

    async def _produce(self) -> None:
        """Build one frame every 1/hz wall seconds and offer it to every client."""
        while True:
            try:
                payload = self._frame_json()
            except Exception:  # a bug here must not end the flight: log, go on
                self._failures += 1
                if self._failures in (1, 10, 100):
                    log.exception("live view: building a frame failed (%d times)", self._failures)
            else:
                self.latest = payload
                self.frames += 1
                for q in self._clients:
                    if q.full():
                        q.get_nowait()  # a slow client skips a frame, never queues them
                    q.put_nowait(payload)
            await self._sleep(1.0 / self.s.hz)

    def _counters(self) -> dict[str, int]:
        out = {
            "uploads_refused_http": sum(
                v for k, v in self.intake.uploads.items() if k != "accepted"
            )
        }
        mqtt = getattr(self.svc, "mqtt", None)
        if mqtt is not None:
            out["uploads_refused_mqtt"] = sum(v for k, v in mqtt.uploads.items() if k != "accepted")
        return out

    def _frame_dict(self) -> dict:
        st = self.svc.status()
        self.events.observe(st)
        f = frame(st, list(self.events.items), self._counters())
        self.history.add(f["metrics"])
        return f

    def _frame_json(self) -> str:
        return json.dumps(self._frame_dict(), allow_nan=False, separators=(",", ":"))

    # -- pages ---------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(body=self._static["index.html"], content_type="text/html")

    async def _asset(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in _STATIC or name == "index.html":
            return _error(404, f"no such file {name!r}")
        return web.Response(body=self._static[name], content_type=_STATIC[name])

    async def _status(self, request: web.Request) -> web.Response:
        body = self.latest if self.latest is not None else self._frame_json()
        return web.Response(text=body, content_type="application/json")

    def _hello(self) -> str:
        return json.dumps(
            {
                "history": self.history.points,
                "convergence_m": CONVERGED_M,
                "hz": self.s.hz,
                "max_upload_bytes": self.s.max_upload_bytes,
            },
            allow_nan=False,
            separators=(",", ":"),
        )

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        if len(self._clients) >= MAX_CLIENTS:
            return _error(503, f"at most {MAX_CLIENTS} live views at once")
        resp = web.StreamResponse(
            headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store", **_HEADERS}
        )
        await resp.prepare(request)
        q: asyncio.Queue[str] = asyncio.Queue(maxsize=2)
        self._clients.add(q)
        closing = asyncio.ensure_future(self._closing.wait())
        try:
            await resp.write(f"event: hello\ndata: {self._hello()}\n\n".encode())
            if self.latest is not None:
                await resp.write(f"event: frame\ndata: {self.latest}\n\n".encode())
            while not self._closing.is_set():
                get = asyncio.ensure_future(q.get())
                done, _ = await asyncio.wait(
                    {get, closing}, timeout=15.0, return_when="FIRST_COMPLETED"
                )
                if get in done:
                    await resp.write(f"event: frame\ndata: {get.result()}\n\n".encode())
                else:
                    get.cancel()
                    if not done:
                        await resp.write(b": keep-alive\n\n")
        except (ConnectionError, RuntimeError):
            pass  # the page went away (RuntimeError: aiohttp's closing transport)
        finally:
            self._clients.discard(q)
            closing.cancel()
        return resp

    # -- actions -------------------------------------------------------------------------
    def _authorised(self, request: web.Request) -> web.Response | None:
        """None if the request carries the token, else the 401 to answer."""
        if bearer_ok(request.headers.get("Authorization"), self.s.token):
            return None
        log.warning("live view: refused an unauthenticated %s %s", request.method, request.path)
        resp = _error(401, "operator token required: Authorization: Bearer <token>")
        resp.headers["WWW-Authenticate"] = 'Bearer realm="gcs"'
        return resp

    async def _upload(self, request: web.Request) -> web.Response:
        if (refused := self._authorised(request)) is not None:
            return refused
        name = request.query.get("name", "upload.yaml")
        if not _NAME.fullmatch(name):
            return _error(400, "name must be 1-64 of A-Z a-z 0-9 _ . - (the file's name)")
        cap = self.s.max_upload_bytes
        declared = request.content_length
        if declared is not None and declared > cap:
            ack = await self.intake.handle(None, name, digest="", size=declared)
            self.events.add(self.svc.mission_time(), "upload", f"{name} refused: too large")
            return web.json_response(ack, status=413)
        data = await request.content.read(cap + 1)
        if len(data) > cap:
            ack = await self.intake.handle(None, name, digest="", size=len(data))
            self.events.add(self.svc.mission_time(), "upload", f"{name} refused: too large")
            return web.json_response(ack, status=413)
        ack = await self.intake.handle(data, name)
        outcome = f"accepted: {ack['mission']}" if ack["accepted"] else f"refused ({ack['reason']})"
        self.events.add(self.svc.mission_time(), "upload", f"{name} {outcome}")
        return web.json_response(ack, status=200 if ack["accepted"] else 422)

    async def _hold(self, request: web.Request) -> web.Response:
        if (refused := self._authorised(request)) is not None:
            return refused
        if not self.svc.status().flying:
            return _error(409, "not flying yet: the vehicles are not under the service's control")
        async with self._action:
            await self.svc.operator_hold()
        return web.json_response({"hold": True, "modes": self._modes()})

    async def _resume(self, request: web.Request) -> web.Response:
        if (refused := self._authorised(request)) is not None:
            return refused
        if not self.svc.status().operator_hold:
            return _error(409, "no operator HOLD in force")
        async with self._action:
            self.svc.operator_resume()
        return web.json_response({"hold": False, "modes": self._modes()})

    def _modes(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for v in self.svc.status().vehicles:
            out[v.mode or "unknown"] = out.get(v.mode or "unknown", 0) + 1
        return out


async def _bounded(coro, seconds: float) -> None:
    """Await ``coro`` (as a task) at most ``seconds``, through repeated cancellations
    (the service's shutdown cancels its tasks again every 0.1 s); then re-raise one."""
    task = asyncio.ensure_future(coro)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + seconds
    cancelled = False
    while not task.done() and loop.time() < deadline:
        try:
            await asyncio.wait({task}, timeout=max(0.0, deadline - loop.time()))
        except asyncio.CancelledError:
            cancelled = True
    if not task.done():
        task.cancel()
        log.warning("live view: the HTTP server did not close within %.1f s", seconds)
    elif not task.cancelled() and task.exception() is not None:
        log.warning("live view: closing the HTTP server: %r", task.exception())
    if cancelled:
        raise asyncio.CancelledError
