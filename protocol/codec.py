"""MAVLink 2 codec: datagram bytes <-> frozen messages. No I/O; the only pymavlink user.

pymavlink is used as a codec only: its generated dialect (``pymavlink.dialects.v20.common``)
provides the message definitions (wire layout, ``crc_extra``) and its ``MAVLink`` class
packs single messages; :mod:`protocol.crc` takes pymavlink's checksum. ``mavutil`` is
never used.

* :class:`Decoder` parses whole UDP datagrams. Framing is done here rather than with
  pymavlink's ``parse_buffer`` state machine because a datagram is self-contained: a
  truncated frame must not poison the next datagram, every fault must be counted by
  kind, and the hot receive path must be cheap (a few µs per message). Payload layouts
  and CRC extras still come from pymavlink's tables (the typed classes of
  :mod:`protocol.messages`, generated from the same XML, are checked against them) and
  the checksum is pymavlink's (:func:`protocol.crc.mcrf4xx`). ``decode`` never raises
  on input.
* :class:`Encoder` / :func:`encode` pack one message with pymavlink's ``MAVLink``.
* :class:`BatchEncoder` packs one message type for many senders at once with numpy
  (payloads, MAVLink 2 zero-truncation and the CRC, :func:`protocol.crc.mcrf4xx_rows`,
  vectorised over rows); it produces
  byte-for-byte what pymavlink produces (tested) and is what makes telemetry for
  hundreds of vehicles affordable. :func:`concat_rows` joins several batches into one
  datagram per sender.

Signing (issue 5, :mod:`protocol.signing`): ``Decoder(signing=verifier)`` makes signing
required on a link: signed frames are verified (bad signature, replay) and unsigned ones
rejected unless the policy allows them, each rejection counted by kind. Without a
policy, signed frames are parsed and their 13-byte signature skipped (or handed to the
plain ``verify_signature`` hook). ``Encoder(..., signer=)`` and
``BatchEncoder(..., signer=)`` produce signed frames.

What the codec guarantees, and what it leaves to its callers (tested by
``tests/test_codec_fuzz.py`` on more than 10^5 hostile datagrams):

* ``Decoder.decode`` never raises, whatever the bytes; every input it drops is counted
  in exactly one :class:`DecodeCounters` field (``errors`` is their sum).
* The encoders raise only :class:`fcbase.errors.ProtocolError` (a ``ValueError``) for a
  message that does not fit the wire (a caller's bug), and the signer only
  ``ProtocolError`` for bytes that are not one unsigned MAVLink 2 frame.
* It does **not** validate semantics. A float field decodes to whatever the sender put
  there, NaN, ±inf and 3e38 included; an integer to any value of its wire type
  (``time_boot_ms = 0xFFFFFF00`` is a valid frame). Every caller that acts on a value
  (the vehicles' handlers, the service's telemetry intake) checks it for finiteness,
  range and plausibility itself, at the point where it knows what is plausible.
"""

from __future__ import annotations

import functools
import operator
import re
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as _dialect

from fcbase.errors import ProtocolError
from protocol.crc import mcrf4xx as _mcrf4xx
from protocol.crc import mcrf4xx_rows
from protocol.messages import MESSAGE_TYPES, GenericMessage, Message
from protocol.signing import SignatureResult, Signer

__all__ = [
    "MAVLINK_SIGNATURE_LEN",
    "BatchEncoder",
    "DecodeCounters",
    "Decoder",
    "Encoder",
    "FrameSpan",
    "PacketBatch",
    "SigningPolicy",
    "concat_rows",
    "crc_extra",
    "encode",
    "frame_spans",
    "message_id",
    "message_name",
    "target_offset",
]

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HDR_V2 = 10
_HDR_V1 = 6
_IFLAG_SIGNED = 0x01
MAVLINK_SIGNATURE_LEN = 13
"""Length of the MAVLink 2 signature block (link id, 48-bit timestamp, 48-bit signature)."""

_MAP: Mapping[int, Any] = _dialect.mavlink_map


_BY_NAME: dict[str, int] = {cls.msgname: mid for mid, cls in _MAP.items()}


def message_id(name: str) -> int:
    """The MAVLink id of message ``name`` (e.g. ``"HEARTBEAT"`` → 0)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ProtocolError(f"unknown MAVLink message name {name!r}") from None


def message_name(msgid: int) -> str:
    """The MAVLink name of message id ``msgid``."""
    try:
        return str(_MAP[msgid].msgname)
    except KeyError:
        raise ProtocolError(f"unknown MAVLink message id {msgid}") from None


def crc_extra(msgid: int) -> int:
    """The CRC_EXTRA seed byte of message ``msgid``."""
    return int(_MAP[msgid].crc_extra)


# --------------------------------------------------------------------------- decoding


@dataclass(slots=True)
class DecodeCounters:
    """What a :class:`Decoder` has seen. Every dropped input is counted exactly once.

    * ``bad_crc``: a complete frame of a known message whose checksum did not match;
    * ``malformed``: bytes that are not a frame (garbage runs between frames, a frame
      cut short by the end of the datagram, unknown incompatibility flags);
    * ``unknown_msgid``: a complete frame whose message id this dialect does not know
      (its CRC cannot be checked);
    * ``bad_signature``: a signed frame whose signature the policy (or hook) rejected;
    * ``replayed``: a correctly signed frame refused by replay protection (timestamp not
      newer than its stream's last, or a new stream too far in the past);
    * ``future``: a correctly signed frame dated beyond the policy's forward limit
      (``Verifier(max_ahead=)``);
    * ``unsigned_rejected``: an unsigned frame (MAVLink 1 included) on a link that
      requires signing.

    ``signed`` counts signed frames seen (accepted or not); it is not an error.
    """

    datagrams: int = 0
    bytes: int = 0
    messages: int = 0
    bad_crc: int = 0
    malformed: int = 0
    unknown_msgid: int = 0
    bad_signature: int = 0
    signed: int = 0
    mavlink1: int = 0
    replayed: int = 0
    unsigned_rejected: int = 0
    future: int = 0

    @property
    def errors(self) -> int:
        """Total dropped inputs."""
        return (
            self.bad_crc
            + self.malformed
            + self.unknown_msgid
            + self.bad_signature
            + self.replayed
            + self.unsigned_rejected
            + self.future
        )

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


_STRUCT_TO_NUMPY = {
    "B": "u1",
    "b": "i1",
    "H": "<u2",
    "h": "<i2",
    "I": "<u4",
    "i": "<i4",
    "Q": "<u8",
    "q": "<i8",
    "f": "<f4",
    "d": "<f8",
    "c": "S1",
}
_FMT_TOKEN = re.compile(r"(\d*)([a-zA-Z])")


def _wire_layout(cls: Any) -> list[tuple[str, int, str]]:
    """(field, count, struct code) in wire order; count > 1 for arrays, 's' for char[]."""
    tokens = _FMT_TOKEN.findall(cls.unpacker.format.lstrip("<"))
    if len(tokens) != len(cls.ordered_fieldnames):
        raise ProtocolError(f"cannot map the wire format of {cls.msgname}")
    out = []
    for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        out.append((name, int(count) if count else 1, code))
    return out


@functools.cache
def _field_layout(cls: Any) -> dict[str, tuple[int, str]]:
    """field → (count, struct code) of :func:`_wire_layout`, once per message class (the
    encoder asked for it on every frame: a regex over the struct format each time)."""
    return {name: (count, code) for name, count, code in _wire_layout(cls)}


def _decode_str(b: bytes) -> str:
    return b.split(b"\x00", 1)[0].decode("ascii", errors="replace")


@dataclass(frozen=True, slots=True)
class _Plan:
    """How to turn one message's payload into a :class:`Message` (built once per id)."""

    msgid: int
    name: str
    size: int
    crc_extra: int
    extra_byte: bytes
    unpack: Callable[[bytes], tuple[Any, ...]]
    typed: type[Message] | None
    names: tuple[str, ...]
    pick: Callable[[tuple[Any, ...]], Sequence[Any]]


def _make_plan(msgid: int) -> _Plan | None:
    cls = _MAP.get(msgid)
    if cls is None:
        return None
    layout = _wire_layout(cls)
    # Index of each wire field in the flat unpacked tuple.
    starts: dict[str, tuple[int, int, str]] = {}
    pos = 0
    for name, count, code in layout:
        if code == "s":
            starts[name] = (pos, 1, "str")
            pos += 1
        elif count > 1:
            starts[name] = (pos, count, "array")
            pos += count
        else:
            starts[name] = (pos, 1, "scalar")
            pos += 1
    names = tuple(cls.fieldnames)
    simple = all(starts[n][2] == "scalar" for n in names)
    if simple:
        idx = [starts[n][0] for n in names]
        getter = operator.itemgetter(*idx)
        pick: Callable[[tuple[Any, ...]], Sequence[Any]] = (
            getter if len(idx) > 1 else (lambda t, g=getter: (g(t),))
        )
    else:
        spec = [starts[n] for n in names]

        def pick(t: tuple[Any, ...], spec: list[tuple[int, int, str]] = spec) -> list[Any]:
            out: list[Any] = []
            for p, c, kind in spec:
                if kind == "scalar":
                    out.append(t[p])
                elif kind == "str":
                    out.append(_decode_str(t[p]))
                else:
                    out.append(tuple(t[p : p + c]))
            return out

    typed = MESSAGE_TYPES.get(msgid)
    if typed is not None:
        typed_names = tuple(f.name for f in fields(typed) if not f.kw_only)
        if typed_names != names:
            raise ProtocolError(f"{typed.__name__} fields {typed_names} != MAVLink {names}")
        if typed.crc_extra != cls.crc_extra:  # type: ignore[attr-defined]
            raise ProtocolError(f"{typed.__name__} CRC_EXTRA differs from pymavlink's")
    return _Plan(
        msgid,
        cls.msgname,
        cls.unpacker.size,
        cls.crc_extra,
        bytes((cls.crc_extra,)),
        cls.unpacker.unpack,
        typed,
        names,
        pick,
    )


_PLANS: dict[int, _Plan | None] = {}


def _plan(msgid: int) -> _Plan | None:
    try:
        return _PLANS[msgid]
    except KeyError:
        p = _PLANS[msgid] = _make_plan(msgid)
        return p


class SigningPolicy(Protocol):
    """What a :class:`Decoder` asks a signing link (:class:`protocol.signing.Verifier`)."""

    def check(self, frame: bytes, src_system: int, src_component: int) -> int:
        """A :class:`protocol.signing.SignatureResult` for one complete signed frame."""
        ...

    def accept_unsigned(self, msgid: int, src_system: int, src_component: int) -> bool:
        """Whether an unsigned frame of ``msgid`` may pass."""
        ...

    def explain(self, src_system: int, who: str | None = None) -> str | None:
        """Why frames from ``src_system`` are refused, as a sentence (None: they are not)."""
        ...


class Decoder:
    """Parses datagrams into messages; counts and drops everything else.

    Args:
        accept_mavlink1: also parse MAVLink 1 frames (``0xFE``); counted in ``mavlink1``.
        verify_signature: hook for signed frames, ``f(frame_bytes, src_system,
            src_component) -> bool``; None accepts signed frames unverified. Unsigned
            frames are not shown to it.
        signing: the link's signing policy (a :class:`protocol.signing.Verifier`):
            signing is then required: every signed frame is verified and every unsigned
            one (MAVLink 1 included) is dropped unless the policy allows it, each
            rejection counted (``bad_signature``, ``replayed``, ``future``,
            ``unsigned_rejected``).
            None (the default) leaves decoding as without signing.

    One decoder per link keeps the counters per link. ``decode`` never raises.
    """

    def __init__(
        self,
        *,
        accept_mavlink1: bool = True,
        verify_signature: Callable[[bytes, int, int], bool] | None = None,
        signing: SigningPolicy | None = None,
    ) -> None:
        if signing is not None and verify_signature is not None:
            raise ValueError("give signing or verify_signature, not both")
        self.counters = DecodeCounters()
        self.accept_mavlink1 = accept_mavlink1
        self.verify_signature = verify_signature
        self.signing = signing

    def decode(self, datagram: bytes | bytearray | memoryview) -> list[Message]:
        """All valid messages in ``datagram``, in order. Never raises on bad input."""
        buf = bytes(datagram)
        c = self.counters
        c.datagrams += 1
        n = len(buf)
        c.bytes += n
        out: list[Message] = []
        i = 0
        v1 = self.accept_mavlink1
        while i < n:
            stx = buf[i]
            if stx != _STX_V2 and (stx != _STX_V1 or not v1):
                j2 = buf.find(b"\xfd", i)
                j1 = buf.find(b"\xfe", i) if v1 else -1
                j = j2 if j1 < 0 else (j1 if j2 < 0 else min(j1, j2))
                c.malformed += 1  # a garbage run (before the next start byte, or trailing)
                if j < 0:
                    break
                i = j
            try:
                i = self._frame(buf, i, n, out)
            except Exception:  # pragma: no cover - a defect here must not kill a link
                c.malformed += 1
                i += 1
        return out

    def _frame(self, buf: bytes, i: int, n: int, out: list[Message]) -> int:  # noqa: PLR0911
        """Parse the frame starting at ``buf[i]``; return where to continue."""
        c = self.counters
        v2 = buf[i] == _STX_V2
        hdr = _HDR_V2 if v2 else _HDR_V1
        if i + hdr + 2 > n:
            c.malformed += 1
            return i + 1
        plen = buf[i + 1]
        if v2:
            iflags = buf[i + 2]
            if iflags & ~_IFLAG_SIGNED:
                c.malformed += 1
                return i + 1
            sig = MAVLINK_SIGNATURE_LEN if iflags & _IFLAG_SIGNED else 0
            seq, sysid, compid = buf[i + 4], buf[i + 5], buf[i + 6]
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        else:
            sig = 0
            seq, sysid, compid, msgid = buf[i + 2], buf[i + 3], buf[i + 4], buf[i + 5]
        end = i + hdr + plen + 2 + sig
        if end > n:
            c.malformed += 1  # cut short; a real frame may start inside, so resync
            return i + 1
        plan = _plan(msgid)
        if plan is None:
            c.unknown_msgid += 1
            return end
        body_end = i + hdr + plen
        crc = _mcrf4xx(plan.extra_byte, _mcrf4xx(buf[i + 1 : body_end]))
        if crc != (buf[body_end] | (buf[body_end + 1] << 8)):
            c.bad_crc += 1
            return end
        policy = self.signing
        if sig:
            c.signed += 1
            if policy is not None:
                verdict = policy.check(buf[i:end], sysid, compid)
                if verdict:
                    if verdict == SignatureResult.BAD_SIGNATURE:
                        c.bad_signature += 1
                    elif verdict == SignatureResult.FUTURE:
                        c.future += 1
                    else:
                        c.replayed += 1
                    return end
            elif self.verify_signature is not None and not self.verify_signature(
                buf[i:end], sysid, compid
            ):
                c.bad_signature += 1
                return end
        elif policy is not None and not policy.accept_unsigned(msgid, sysid, compid):
            c.unsigned_rejected += 1
            return end
        if not v2:
            c.mavlink1 += 1
        payload = buf[i + hdr : body_end]
        if plen < plan.size:
            payload += bytes(plan.size - plen)
        elif plen > plan.size:
            payload = payload[: plan.size]  # extension fields this dialect does not know
        values = plan.pick(plan.unpack(payload))
        if plan.typed is not None:
            msg: Message = plan.typed(
                *values,
                src_system=sysid,
                src_component=compid,
                packet_seq=seq,
                signed=bool(sig),
            )
        else:
            msg = GenericMessage(
                plan.name,
                msgid,
                dict(zip(plan.names, values, strict=True)),
                src_system=sysid,
                src_component=compid,
                packet_seq=seq,
                signed=bool(sig),
            )
        c.messages += 1
        out.append(msg)
        return end


# --------------------------------------------------------------------------- encoding


def _pm_args(msg: Message) -> tuple[Any, list[Any]]:
    """The pymavlink class and constructor arguments for ``msg``."""
    msgid = msg.msg_id  # type: ignore[attr-defined]
    cls = _MAP.get(msgid)
    if cls is None:
        raise ProtocolError(f"cannot encode message id {msgid}: not in the dialect")
    values = msg.fields_dict()
    layout = _field_layout(cls)
    args: list[Any] = []
    for name in cls.fieldnames:
        count, code = layout[name]
        v = values.get(name, 0)
        if code == "s":
            if isinstance(v, str):
                v = v.encode("ascii", errors="replace")
            elif isinstance(v, bytes | bytearray | memoryview):
                v = bytes(v)
            elif isinstance(v, int) and not isinstance(v, bool) and v == 0:
                v = b""  # a field left at its default
            else:
                raise ProtocolError(f"{cls.msgname}.{name} is text, got {type(v).__name__}")
        elif count > 1:
            v = list(v) if isinstance(v, Iterable) else [v] * count
            if len(v) != count:
                raise ProtocolError(f"{cls.msgname}.{name} needs {count} values, got {len(v)}")
        args.append(v)
    return cls, args


class Encoder:
    """Packs messages as one MAVLink 2 sender ``(system, component)``; owns the sequence number.

    Args:
        system, component: the sender.
        seq: the first sequence number.
        signer: sign every frame (:class:`protocol.signing.Signer`); None: unsigned.
            The ``signer`` attribute may be set or cleared later.

    ``mav`` is the underlying pymavlink ``MAVLink(None, system, component)``; it packs
    unsigned frames and ``signer`` signs them (pymavlink's own ``signing`` is unused).
    """

    def __init__(
        self, system: int, component: int, *, seq: int = 0, signer: Signer | None = None
    ) -> None:
        self.mav = _dialect.MAVLink(None, system, component)
        self.mav.seq = seq & 0xFF
        self.signer = signer

    @property
    def system(self) -> int:
        return int(self.mav.srcSystem)

    @system.setter
    def system(self, value: int) -> None:
        self.mav.srcSystem = int(value)

    @property
    def component(self) -> int:
        return int(self.mav.srcComponent)

    @component.setter
    def component(self, value: int) -> None:
        self.mav.srcComponent = int(value)

    @property
    def seq(self) -> int:
        """Sequence number of the next frame."""
        return int(self.mav.seq)

    @seq.setter
    def seq(self, value: int) -> None:
        self.mav.seq = int(value) & 0xFF

    def encode(self, msg: Message) -> bytes:
        """One MAVLink 2 frame for ``msg``; advances the sequence number.

        Raises:
            ProtocolError: a field does not fit its MAVLink type (a bug in the caller),
                e.g. an integer out of its range or a float beyond float32 (3.4e38).
        """
        cls, args = _pm_args(msg)
        try:
            frame = cls(*args).pack(self.mav)
        except (struct.error, TypeError, ValueError, OverflowError) as e:
            raise ProtocolError(f"cannot encode {cls.msgname}: {e}") from e
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        if self.signer is not None:
            return self.signer.sign(frame)
        return bytes(frame)


def encode(
    msg: Message, *, system: int, component: int, seq: int = 0, signer: Signer | None = None
) -> bytes:
    """One MAVLink 2 frame for ``msg`` from ``(system, component)`` with sequence ``seq``.

    Stateless convenience; a link that sends many messages keeps an :class:`Encoder`.
    """
    return Encoder(system, component, seq=seq, signer=signer).encode(msg)


# --------------------------------------------------------------------------- batches


@dataclass(frozen=True, slots=True)
class PacketBatch:
    """``len(length)`` frames of one message type: frame i is ``data[i, :length[i]]``."""

    data: np.ndarray
    """(n, W) uint8, W = header + full payload + checksum (+ 13 when signed)."""
    length: np.ndarray
    """(n,) int64 frame lengths after MAVLink 2 zero-truncation (signature included)."""

    def __len__(self) -> int:
        return int(self.length.shape[0])

    def frame(self, i: int) -> bytes:
        """Frame ``i`` as bytes."""
        return self.data[i, : self.length[i]].tobytes()


class BatchEncoder:
    """Packs one message type for many senders at once (numpy, no per-message Python).

    Args:
        msg: the message type (typed class) or its MAVLink name.
        signer: sign every frame (:class:`protocol.signing.Signer`, a vectorised
            post-pass); None: unsigned. The ``signer`` attribute may be set later.
        jit: :mod:`protocol.encodejit` to frame the rows with its compiled
            :func:`~protocol.encodejit.frame_rows` (the same bytes; the ``jit``
            attribute may be set later); None: numpy.

    Field values are arrays of shape (n,) (or (n, k) for array fields; scalars
    broadcast), in MAVLink units; missing fields are zero. Out-of-range integers in
    integer arrays wrap as numpy casts do, so callers clip where it matters; a value
    numpy refuses to cast (a Python int out of range, NaN into an integer field, a wrong
    shape, an unknown field) raises :class:`fcbase.errors.ProtocolError`.
    """

    def __init__(self, msg: type[Message] | str, *, signer: Signer | None = None, jit=None) -> None:
        self.signer = signer
        self.jit = jit
        msgid = message_id(msg) if isinstance(msg, str) else msg.msg_id  # type: ignore[attr-defined]
        cls = _MAP[msgid]
        self.msgid = msgid
        self.name: str = cls.msgname
        self.crc_extra = int(cls.crc_extra)
        layout = _wire_layout(cls)
        dt = []
        for name, count, code in layout:
            if code == "s":
                dt.append((name, f"S{count}"))
            elif count > 1:
                dt.append((name, _STRUCT_TO_NUMPY[code], (count,)))
            else:
                dt.append((name, _STRUCT_TO_NUMPY[code]))
        self.dtype = np.dtype(dt)
        self.size = int(cls.unpacker.size)
        if self.dtype.itemsize != self.size:
            raise ProtocolError(f"numpy layout of {self.name} does not match its wire size")
        self.field_names = tuple(cls.fieldnames)
        self.width = _HDR_V2 + self.size + 2
        self._id_bytes = (msgid & 0xFF, (msgid >> 8) & 0xFF, (msgid >> 16) & 0xFF)

    def payloads(self, values: Mapping[str, Any], n: int) -> np.ndarray:
        """(n, size) uint8: the n payloads in wire order, untruncated (the fields as
        :meth:`encode` takes them; :mod:`protocol.encodejit` frames them)."""
        rec = np.zeros(n, dtype=self.dtype)
        for name, v in values.items():
            try:
                rec[name] = v
            except (ValueError, TypeError, OverflowError, KeyError) as e:
                raise ProtocolError(f"cannot encode {self.name}.{name}: {e}") from e
        return rec.view(np.uint8).reshape(n, self.size)

    def encode(
        self,
        values: Mapping[str, Any],
        *,
        system: np.ndarray | int,
        component: np.ndarray | int,
        seq: np.ndarray | int,
        n: int | None = None,
        channels: np.ndarray | None = None,
    ) -> PacketBatch:
        """Frames for n senders: ``values[field][i]`` from ``(system[i], component[i])``.

        ``n`` defaults to the length of ``system`` (or ``seq``) when that is an array.
        ``channels`` only matters when signing: see :meth:`protocol.signing.Signer.sign_rows`
        (pass the destination of each row when the rows go to different receivers).
        """
        if n is None:
            for a in (system, seq, component):
                if np.ndim(a):
                    n = len(a)  # type: ignore[arg-type]
                    break
            else:
                n = 1
        payload = self.payloads(values, n)
        if self.jit is not None:
            # the header's integers cast into uint8 as the numpy path's column writes do
            hdr = np.empty((n, 3), dtype=np.uint8)
            hdr[:, 0] = seq
            hdr[:, 1] = system
            hdr[:, 2] = component
            buf, length = self.jit.frame_rows(payload, hdr, self.msgid, self.crc_extra, self.width)
            if self.signer is not None:
                return PacketBatch(*self.signer.sign_rows(buf, length, channels))
            return PacketBatch(buf, length)
        size = self.size
        nz = payload != 0
        last = size - np.argmax(nz[:, ::-1], axis=1)
        plen = np.where(nz.any(axis=1), last, 1)
        w = self.width
        buf = np.zeros((n, w), dtype=np.uint8)
        buf[:, 0] = _STX_V2
        buf[:, 1] = plen
        buf[:, 4] = seq
        buf[:, 5] = system
        buf[:, 6] = component
        buf[:, 7], buf[:, 8], buf[:, 9] = self._id_bytes
        buf[:, _HDR_V2 : _HDR_V2 + size] = payload
        end = _HDR_V2 + plen  # checksum position
        crc = mcrf4xx_rows(buf, end, self.crc_extra)
        rows = np.arange(n)
        buf[rows, end] = crc & 0xFF
        buf[rows, end + 1] = crc >> 8
        if self.signer is not None:
            return PacketBatch(*self.signer.sign_rows(buf, end + 2, channels))
        return PacketBatch(buf, end + 2)


def concat_rows(
    parts: Sequence[tuple[np.ndarray, PacketBatch]], n: int
) -> tuple[np.ndarray, bytes, np.ndarray]:
    """Join batches into one byte string per sender.

    Args:
        parts: ``(rows, batch)`` pairs: batch frame i belongs to sender ``rows[i]``
            (indices into 0..n−1, unique within a batch).
        n: number of senders.

    Returns:
        ``(senders, data, offsets)``: the senders that have anything, in increasing
        order; the concatenated frames; and ``offsets`` (len(senders) + 1) so that
        sender ``senders[j]``'s datagram is ``data[offsets[j]:offsets[j+1]]``. Frames of
        one sender keep the order of ``parts``.
    """
    if not parts:
        return np.zeros(0, dtype=np.int64), b"", np.zeros(1, dtype=np.int64)
    present = np.zeros(n, dtype=bool)
    for rows, _ in parts:
        present[rows] = True
    senders = np.flatnonzero(present)
    slot = np.full(n, -1, dtype=np.int64)
    slot[senders] = np.arange(len(senders))
    total_w = sum(b.data.shape[1] for _, b in parts)
    mat = np.zeros((len(senders), total_w), dtype=np.uint8)
    keep = np.zeros((len(senders), total_w), dtype=bool)
    col = 0
    for rows, b in parts:
        w = b.data.shape[1]
        r = slot[rows]
        mat[r, col : col + w] = b.data
        keep[r, col : col + w] = np.arange(w)[None, :] < b.length[:, None]
        col += w
    data = mat[keep].tobytes()
    offsets = np.zeros(len(senders) + 1, dtype=np.int64)
    np.cumsum(keep.sum(axis=1), out=offsets[1:])
    return senders, data, offsets


# --------------------------------------------------------------------------- routing

_SIZES = {"B": 1, "b": 1, "c": 1, "H": 2, "h": 2, "I": 4, "i": 4, "f": 4, "Q": 8, "q": 8, "d": 8}
_TARGET_OFFSETS: dict[int, int | None] = {}


def target_offset(msgid: int) -> int | None:
    """Byte offset of ``target_system`` in message ``msgid``'s payload (wire order), or
    None when the message has no target (broadcast: HEARTBEAT, TIMESYNC, ...) or its id is
    unknown to this dialect."""
    try:
        return _TARGET_OFFSETS[msgid]
    except KeyError:
        pass
    cls = _MAP.get(msgid)
    off: int | None = None
    if cls is not None:
        pos = 0
        for name, count, code in _wire_layout(cls):
            if name == "target_system":
                off = pos
                break
            pos += count * _SIZES.get(code, 1)
    _TARGET_OFFSETS[msgid] = off
    return off


@dataclass(frozen=True, slots=True)
class FrameSpan:
    """One frame of a datagram as its header says (nothing verified: no CRC, no signature)."""

    start: int
    end: int
    sysid: int
    msgid: int
    target: int
    """The frame's ``target_system`` (0: broadcast, or the message has no target)."""


def frame_spans(buf: bytes) -> tuple[list[FrameSpan], int]:
    """Split ``buf`` into its MAVLink frames by their headers, for routing a datagram of
    several systems (one UDP port for a fleet, a MAVLink router) before each system's own
    :class:`Decoder` checks them. Returns the spans and the count of bytes that belong to
    no frame (garbage, a frame cut short). Never raises."""
    spans: list[FrameSpan] = []
    n = len(buf)
    i = 0
    junk = 0
    while i < n:
        stx = buf[i]
        if stx == _STX_V2:
            hdr = _HDR_V2
        elif stx == _STX_V1:
            hdr = _HDR_V1
        else:
            i += 1
            junk += 1
            continue
        if i + hdr + 2 > n:
            junk += n - i
            break
        plen = buf[i + 1]
        if hdr == _HDR_V2:
            sig = MAVLINK_SIGNATURE_LEN if buf[i + 2] & _IFLAG_SIGNED else 0
            sysid = buf[i + 5]
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        else:
            sig = 0
            sysid, msgid = buf[i + 3], buf[i + 5]
        end = i + hdr + plen + 2 + sig
        if end > n:
            i += 1  # cut short, or a start byte inside garbage: resync on the next one
            junk += 1
            continue
        off = target_offset(msgid)
        target = buf[i + hdr + off] if off is not None and off < plen else 0
        spans.append(FrameSpan(i, end, sysid, msgid, target))
        i = end
    return spans, junk
