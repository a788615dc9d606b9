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
from typing import TYPE_CHECKING

from gcs.errors import MissionError
from gcs.service.receiver import lower_priority

if TYPE_CHECKING:  # the child lowers its priority before it imports the mission stack
    from gcs.mission import FlightConstraints
    from gcs.scenario import Scenario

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


class UploadValidator:
    """One validation worker process; ``await validate(...)`` never blocks the event loop."""

    def __init__(self, timeout: float = 10.0) -> None:
        self.timeout = timeout
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._lock = asyncio.Lock()

    def start(self) -> None:
        """Start the worker now (it takes about a second to import the mission stack)."""
        if self._proc is not None and self._proc.is_alive():
            return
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

    def _exchange(self, request: tuple, timeout: float) -> tuple[str, object] | None:
        """Blocking: send, wait at most ``timeout``, receive (run in a thread)."""
        conn = self._conn
        assert conn is not None
        conn.send(request)
        if not conn.poll(timeout):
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
        async with self._lock:
            self.start()
            request = (text, source, allow_disconnected, flying)
            try:
                reply = await asyncio.to_thread(self._exchange, request, self.timeout)
            except asyncio.CancelledError:
                self._kill()  # its reply must not answer the next upload
                raise
            except (EOFError, OSError) as err:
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
