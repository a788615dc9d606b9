"""MQTT control packets cut out of a TCP byte stream (no I/O): what the TCP proxy mode of
the link emulator delays one by one.

MQTT 3.1.1 and 5 share the fixed header: one byte of type (high nibble) and flags (low
nibble), then the remaining length as a variable byte integer of at most four bytes. A
PUBLISH (type 3) starts its variable header with the topic name (u16 big-endian length,
UTF-8); its QoS is flags bits 1-2. Only that much is decoded: the proxy forwards every
packet's bytes unchanged.

Bounds: a remaining length above ``max_packet`` (default 1 MiB, far above the 68-byte
agent states and the statuses) or a length field longer than four bytes is a
:class:`FrameError`, and the proxy closes that connection; nothing is buffered past one
packet.
"""

from __future__ import annotations

from dataclasses import dataclass

from fcbase.errors import FormationError

__all__ = ["PUBLISH", "FrameError", "MqttFramer", "Packet"]

PUBLISH = 3
MAX_PACKET = 1 << 20


class FrameError(FormationError, ValueError):
    """The byte stream is not MQTT (bad length field, or a packet above the bound)."""


@dataclass(frozen=True, slots=True)
class Packet:
    """One whole MQTT control packet: ``data`` its bytes as received; ``kind`` the
    packet type (1..15); for a PUBLISH ``topic`` (None if not valid UTF-8, or empty with
    an MQTT 5 topic alias) and ``qos``."""

    data: bytes
    kind: int
    topic: str | None = None
    qos: int = 0


class MqttFramer:
    """Incremental: :meth:`feed` the bytes read, get the packets completed by them."""

    def __init__(self, max_packet: int = MAX_PACKET) -> None:
        self.max_packet = int(max_packet)
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes held of a packet not yet complete."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Packet]:
        buf = self._buf
        buf += data
        out: list[Packet] = []
        while True:
            header = self._header(buf)
            if header is None:
                return out
            start, length = header
            end = start + length
            if len(buf) < end:
                return out
            out.append(_packet(bytes(buf[:end]), start))
            del buf[:end]

    def _header(self, buf: bytearray) -> tuple[int, int] | None:
        """(start of the variable header, remaining length), None if not all received."""
        length, shift = 0, 0
        for i in range(1, 5):
            if i >= len(buf):
                return None
            b = buf[i]
            length |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                if buf[0] >> 4 == 0:
                    raise FrameError("packet type 0 is reserved")
                if length > self.max_packet:
                    raise FrameError(f"packet of {length} bytes is above {self.max_packet}")
                return i + 1, length
        raise FrameError("remaining length longer than four bytes")


def _packet(data: bytes, start: int) -> Packet:
    kind = data[0] >> 4
    if kind != PUBLISH:
        return Packet(data, kind)
    qos = (data[0] >> 1) & 3
    if len(data) < start + 2:
        return Packet(data, kind, None, qos)
    n = int.from_bytes(data[start : start + 2], "big")
    raw = data[start + 2 : start + 2 + n]
    if len(raw) != n:
        return Packet(data, kind, None, qos)
    try:
        topic: str | None = raw.decode("utf-8")
    except UnicodeDecodeError:
        topic = None
    return Packet(data, kind, topic, qos)


def publish(topic: str, payload: bytes, qos: int = 0, packet_id: int = 1) -> bytes:
    """The bytes of a PUBLISH (MQTT 3.1.1), for tests and benchmarks."""
    t = topic.encode()
    body = len(t).to_bytes(2, "big") + t
    if qos:
        body += packet_id.to_bytes(2, "big")
    body += payload
    n, length = len(body), bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        length.append(b | (0x80 if n else 0))
        if not n:
            break
    return bytes([PUBLISH << 4 | qos << 1]) + bytes(length) + body
