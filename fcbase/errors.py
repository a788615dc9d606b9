"""The project's exception hierarchy.

One root, :class:`FormationError`; every subclass also subclasses the built-in it
resembles, so callers can catch either ``FormationError`` or, say, ``ValueError``.
"""

from __future__ import annotations


class FormationError(Exception):
    """Root of every error this project raises on purpose."""


class ConfigError(FormationError, ValueError):
    """A configuration value is invalid (outside a mission file)."""


class MissionError(FormationError, ValueError):
    """A mission file failed validation.

    ``issues`` holds every problem found, each already formatted as
    ``file:line: key.path: message``; ``str(err)`` joins them one per line.
    """

    def __init__(self, issues: list[str] | tuple[str, ...]) -> None:
        self.issues = tuple(issues)
        super().__init__("\n".join(self.issues))


class ProtocolError(FormationError, ValueError):
    """Bytes or a message from the network could not be decoded or were invalid."""


class LinkTimeoutError(FormationError, TimeoutError):
    """A bounded network wait ran out (a command without its ACK, a vehicle that went silent)."""
