"""Mission uploads validated in a worker process, with a time bound, off the control loop.

Parsing, schema, safety checks and compiling a hostile upload is CPU work: in the daemon's
own process it would hold the GIL (a thread does not help: the control tick waits for the
interpreter either way), so it runs in one long-lived child process started with
``spawn`` (no fork of a process with an event loop and threads). The daemon only sends the
text and waits, without blocking its loop, for the compiled :class:`Scenario` or the
issues. A validation that runs past ``timeout`` has its worker killed and replaced, and
the upload is refused; one validation runs at a time (uploads queue behind it).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
from multiprocessing.connection import Connection
from time import monotonic as _monotonic
from typing import TYPE_CHECKING

from fcbase.errors import MissionError
from gcs.service.receiver import lower_priority

if TYPE_CHECKING:  # the child lowers its priority before it imports the mission stack
    from gcs.core.scenario import Scenario
    from gcs.mission import FlightConstraints

log = logging.getLogger("gcs.upload")


def _worker(conn: Connection) -> None:
    """The child: validate requests until the pipe closes."""
    lower_priority()
    from gcs.mission import load_mission_text

    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:  # the daemon knows from here on that this request is being validated
            conn.send(("started", None))
        except (OSError, ValueError):
            return
        text, source, allow_disconnected, flying = request
        try:
            sc = load_mission_text(
                text, source, allow_disconnected=allow_disconnected, flying=flying
            )
            reply: tuple[str, object] = ("ok", sc)
        except MissionError as err:
            reply = ("rejected", list(err.issues))
        except Exception as err:  # a validator bug must refuse the upload, not kill the worker
            reply = ("rejected", [f"{source}:0: (file): validation failed: {err!r}"])
        try:
            conn.send(reply)
        except (OSError, ValueError):
            return


class _NotStartedError(Exception):
    """The worker ended before it took a request in hand."""

    def __init__(self, cause: BaseException) -> None:
        super().__init__(repr(cause))
        self.cause = cause


class UploadValidator:
    """One validation worker process; ``await validate(...)`` never blocks the event loop."""

    def __init__(self, timeout: float = 10.0) -> None:
        self.timeout = timeout
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._lock = asyncio.Lock()
        self.started = False
        """The worker has taken the request in hand (a death from here on refuses it)."""

    def _usable(self) -> bool:
        """The worker is alive and idle: nothing (no EOF, no stale reply) on its pipe."""
        proc, conn = self._proc, self._conn
        if proc is None or conn is None or not proc.is_alive():
            return False
        try:
            return not conn.poll(0)
        except (OSError, ValueError):
            return False

    def start(self) -> None:
        """Start the worker now (it takes about a second to import the mission stack).

        A worker that died, was killed (even if not yet reaped), or left anything on its
        pipe is replaced: its pipe is never used again."""
        if self._usable():
            return
        old = self._kill()
        if old is not None:
            old.join(timeout=5)
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker, args=(child,), name="upload-validator")
        proc.daemon = True
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent

    def _kill(self) -> multiprocessing.process.BaseProcess | None:
        """SIGKILL the worker; returns it, to be joined (without blocking the loop)."""
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is not None:
            proc.kill()
        return proc

    async def _restart(self) -> None:
        proc = self._kill()
        self.restarts += 1
        if proc is not None:
            await asyncio.to_thread(proc.join, 5)

    def close(self) -> None:
        """Stop the worker (idempotent)."""
        proc = self._kill()
        if proc is not None:
            proc.join(timeout=5)

    def _exchange(self, conn: Connection, request: tuple, timeout: float):
        """Blocking: send, wait at most ``timeout`` in all, receive (run in a thread).

        None on a timeout. A worker that dies before it took the request in hand (killed
        between two uploads, its death not yet seen) raises :class:`_NotStartedError`."""
        deadline = _monotonic() + timeout
        try:
            conn.send(request)
            if not conn.poll(timeout):
                return None
            kind, _ = conn.recv()
        except (EOFError, OSError) as err:
            raise _NotStartedError(err) from None
        if kind != "started":
            raise _NotStartedError(RuntimeError(f"unexpected {kind!r} from the worker"))
        self.started = True
        if not conn.poll(max(0.0, deadline - _monotonic())):
            return None
        return conn.recv()

    async def validate(
        self,
        text: str,
        source: str,
        *,
        allow_disconnected: bool = False,
        flying: FlightConstraints | None = None,
    ) -> Scenario:
        """The compiled mission, or :class:`MissionError` with its issues (a timeout and a
        dead worker are issues too)."""
        try:
            return await self._validate(text, source, allow_disconnected, flying)
        finally:
            self.started = False

    async def _validate(self, text, source, allow_disconnected, flying) -> Scenario:
        async with self._lock:
            request = (text, source, allow_disconnected, flying)
            self.started = False
            try:
                for attempt in range(2):
                    # a worker found dead before it took the request in hand is replaced
                    # and the request sent once more, to a fresh worker
                    await asyncio.to_thread(self.start)
                    conn = self._conn
                    assert conn is not None
                    try:
                        reply = await asyncio.to_thread(self._exchange, conn, request, self.timeout)
                        break
                    except _NotStartedError as err:
                        if attempt:
                            raise err.cause from None
                        log.warning("validation worker gone (%r): restarting it", err.cause)
                        await self._restart()
            except asyncio.CancelledError:
                self._kill()  # its reply must not answer the next upload
                raise
            except (EOFError, OSError, RuntimeError) as err:
                await self._restart()
                raise MissionError(
                    [f"{source}:0: (file): the validation worker died ({err!r}); refused"]
                ) from None
            if reply is None:
                await self._restart()
                log.warning("upload validation exceeded %g s: worker restarted", self.timeout)
                raise MissionError(
                    [f"{source}:0: (file): validation took longer than {self.timeout:g} s; refused"]
                )
        status, payload = reply
        if status == "ok":
            return payload  # type: ignore[return-value]
        raise MissionError(payload)  # type: ignore[arg-type]
