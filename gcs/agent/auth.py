"""Who said it, and was it said before: the agents' keys and their replay marks.

* :func:`load_agent_keys`: the supervisor's ``--agent-keys DIR``, one Ed25519 public key
  (PEM) per agent, named by its vehicle id (``3.pub`` or ``3.pem``): an ack of vehicle 3
  is taken only when signed by that key, so one agent's key cannot speak for another.
* :class:`ReplayMarks`: the newest ``sent_unix`` an agent took of each of the supervisor's
  streams (``switch``: switches and cancels; ``mission``: the retained mission message;
  ``start``: the retained start message), kept in memory and, with a state file
  (``gcs agent --replay-state FILE``), in that file per fleet, written atomically (a
  temporary file in the same directory, fsync, rename) before the message is acted on, so
  an agent restarted refuses what it already took.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
from pathlib import Path

from fcbase.errors import ConfigError
from gcs.service.signed import load_public_key

log = logging.getLogger("gcs.agent")

STREAMS = ("switch", "mission", "start")
STATE_VERSION = 1


def load_agent_keys(directory: str | os.PathLike[str]) -> dict[int, tuple[bytes, ...]]:
    """The raw Ed25519 public key of each agent in ``directory``: ``<vehicle id>.pub`` or
    ``<vehicle id>.pem`` (PEM, as ``--upload-keys`` takes them), by vehicle id."""
    d = Path(directory)
    if not d.is_dir():
        raise ConfigError(f"--agent-keys {d}: not a directory")
    keys: dict[int, tuple[bytes, ...]] = {}
    for f in sorted([*d.glob("*.pub"), *d.glob("*.pem")]):
        if not f.stem.isdigit() or not 1 <= int(f.stem) <= 255:
            raise ConfigError(
                f"--agent-keys: {f.name} is not named by a vehicle id: name each agent's "
                "public key <vehicle id>.pub (1..255)"
            )
        keys[int(f.stem)] = (*keys.get(int(f.stem), ()), load_public_key(f))
    if not keys:
        raise ConfigError(f"--agent-keys {d}: no <vehicle id>.pub or .pem public key in it")
    return keys


class ReplayMarks:
    """The newest ``sent_unix`` taken per stream of one fleet (``-inf``: none yet); with
    ``path``, loaded from and saved to that state file (other fleets' marks in it kept)."""

    def __init__(self, fleet: str, path: str | os.PathLike[str] | None = None) -> None:
        self.fleet = fleet
        self.path = None if path is None else Path(path)
        self.marks = dict.fromkeys(STREAMS, -math.inf)
        self.save_errors = 0
        if self.path is not None:
            self.marks.update(self._read().get(fleet, {}))

    def _read(self) -> dict[str, dict[str, float]]:
        """Every fleet's marks in the state file ({} if it does not exist yet)."""
        assert self.path is not None
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise ConfigError(f"replay state {self.path}: {exc}") from None
        try:
            d = json.loads(data.decode())
            if d["version"] != STATE_VERSION or not isinstance(d["fleets"], dict):
                raise ValueError(f"version {d['version']!r}")
            fleets = {}
            for fleet, marks in d["fleets"].items():
                fleets[str(fleet)] = {}
                for stream, v in marks.items():
                    if stream not in STREAMS or isinstance(v, bool) or not isinstance(v, float):
                        raise ValueError(f"{fleet}.{stream}: {v!r:.40}")
                    fleets[str(fleet)][stream] = v
        except (UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(
                f"replay state {self.path} is not one ({exc}): remove it to start without "
                "marks (messages of the last 10 s could then be replayed once)"
            ) from None
        return fleets

    def get(self, stream: str) -> float:
        return self.marks[stream]

    def advance(self, stream: str, sent_unix: float) -> None:
        """``sent_unix`` taken on ``stream``: the mark moves up to it, and is saved."""
        if sent_unix <= self.marks[stream]:
            return
        self.marks[stream] = sent_unix
        if self.path is None:
            return
        try:
            self._save()
        except (OSError, ConfigError) as exc:
            self.save_errors += 1
            log.error("replay state %s not saved (%s): kept in memory only", self.path, exc)

    def _save(self) -> None:
        assert self.path is not None
        fleets = self._read()
        fleets[self.fleet] = {k: v for k, v in self.marks.items() if math.isfinite(v)}
        data = json.dumps({"version": STATE_VERSION, "fleets": fleets}, indent=1).encode()
        parent = self.path.parent
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        dirfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dirfd)
        finally:
            os.close(dirfd)
