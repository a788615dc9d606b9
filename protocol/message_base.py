"""The two base classes of :mod:`protocol.messages`: :class:`Message` and :class:`GenericMessage`.

The typed message classes are generated (``tools/gen_messages.py`` writes
:mod:`protocol.messages`); what they share is written here, by hand. Import both from
:mod:`protocol.messages`, which re-exports them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

__all__ = ["GenericMessage", "Message"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Message:
    """Base of every decoded or to-be-encoded message: the frame header fields."""

    src_system: int = 0
    src_component: int = 0
    packet_seq: int = 0
    signed: bool = False

    def fields_dict(self) -> dict[str, Any]:
        """The MAVLink fields (header fields excluded), in definition order."""
        return {f.name: getattr(self, f.name) for f in fields(self) if not f.kw_only}


@dataclass(frozen=True, slots=True)
class GenericMessage(Message):
    """Any message without a typed class: its name, id and a read-only field mapping."""

    msg_name: str = ""
    msg_id: int = -1
    values: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        if not isinstance(self.values, MappingProxyType):
            object.__setattr__(self, "values", MappingProxyType(dict(self.values)))

    def fields_dict(self) -> dict[str, Any]:
        return dict(self.values)
