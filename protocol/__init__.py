"""MAVLink codec, UDP transports and the link emulator.

The public surface, re-exported here (imported lazily, so ``import protocol.geo`` does
not load pymavlink):

* :mod:`protocol.codec`: :class:`Decoder`, :class:`Encoder`, :func:`encode`,
  :class:`BatchEncoder`, :func:`concat_rows` — with :mod:`protocol.crc` (MAVLink's
  checksum, pymavlink's), the only pymavlink user;
* :mod:`protocol.messages`: the frozen message dataclasses (``Heartbeat``, ...,
  ``GenericMessage``);
* :mod:`protocol.udp`: :class:`UdpEndpoint`, :class:`Inbox`;
* :mod:`protocol.clock`: :class:`Clock`, :class:`WallClock`, :class:`ScaledClock`,
  :class:`SimClock`;
* :mod:`protocol.geo`: :class:`LocalFrame`, ``enu_to_ned`` / ``ned_to_enu``;
* :mod:`protocol.px4`, :mod:`protocol.setpoint`, :mod:`protocol.enums`: PX4 modes,
  SET_POSITION_TARGET type masks, MAVLink enums.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "BatchEncoder": "protocol.codec",
    "DecodeCounters": "protocol.codec",
    "Decoder": "protocol.codec",
    "Encoder": "protocol.codec",
    "PacketBatch": "protocol.codec",
    "concat_rows": "protocol.codec",
    "encode": "protocol.codec",
    "Clock": "protocol.clock",
    "ScaledClock": "protocol.clock",
    "SimClock": "protocol.clock",
    "WallClock": "protocol.clock",
    "LocalFrame": "protocol.geo",
    "enu_to_ned": "protocol.geo",
    "ned_to_enu": "protocol.geo",
    "Datagram": "protocol.udp",
    "EndpointStats": "protocol.udp",
    "Inbox": "protocol.udp",
    "UdpEndpoint": "protocol.udp",
    "GenericMessage": "protocol.messages",
    "Message": "protocol.messages",
    "Px4Mode": "protocol.px4",
    "SetpointKind": "protocol.setpoint",
    "classify_type_mask": "protocol.setpoint",
    "velocity_altitude_setpoint": "protocol.setpoint",
}

__all__ = [
    "BatchEncoder",
    "Clock",
    "Datagram",
    "DecodeCounters",
    "Decoder",
    "Encoder",
    "EndpointStats",
    "GenericMessage",
    "Inbox",
    "LocalFrame",
    "Message",
    "PacketBatch",
    "Px4Mode",
    "ScaledClock",
    "SetpointKind",
    "SimClock",
    "UdpEndpoint",
    "WallClock",
    "classify_type_mask",
    "concat_rows",
    "encode",
    "enu_to_ned",
    "ned_to_enu",
    "velocity_altitude_setpoint",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'protocol' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
