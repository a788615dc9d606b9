"""MAVLink 2 message signing: the key, signing outgoing frames, verifying incoming ones.

The wire format (mavlink.io, "Message Signing"): a signed frame has bit 0x01 of the
incompatibility flags set and 13 bytes appended after the checksum,

    link_id (1) | timestamp (6, little-endian) | signature (6)

    signature = SHA-256(secret_key + header + payload + checksum + link_id + timestamp)[:6]

where ``header`` starts at the 0xFD marker and already has the signed flag set (the
checksum covers the header, so it is computed with the flag set). The timestamp counts
10 µs ticks since 2015-01-01 00:00:00 UTC.

* :class:`SigningKey` is the 32-byte shared secret; :func:`load_key` reads it from a file.
* :class:`Signer` signs frames (:meth:`Signer.sign`) and whole rows of a
  :class:`protocol.codec.PacketBatch` at once (:meth:`Signer.sign_rows`). Its timestamp is
  monotonic: each frame gets ``max(last + 1, now)``. ``Encoder(..., signer=)`` and
  ``BatchEncoder(..., signer=)`` in :mod:`protocol.codec` use it.
* :class:`Verifier` checks signatures and replay protection per stream
  ``(src_system, src_component, link_id)`` and is the signing policy of a
  ``Decoder(signing=verifier)``: with it, unsigned frames are rejected (unless allowed)
  and every rejection is counted by kind. A good signature dated more than
  ``max_ahead`` (60 s) beyond the local clock is refused too (``FUTURE``), so that no
  single frame can drag a link's signing clock far ahead. :meth:`Verifier.explain`
  turns the counts per sender into a sentence ("frames from vehicle 3 fail the
  signature check: wrong key?").
* :class:`SigningState` keeps the timestamps that must survive a restart (the signer's
  last, each stream's last accepted) in a small JSON file, written atomically and at
  most once per ``save_every`` seconds, so that a restart does not reopen a replay window.

The only I/O here is :func:`load_key` reading the key file and :class:`SigningState`
reading and writing its state file; time comes from injected callables
(:meth:`protocol.clock.WallClock.unix` / ``now`` by default).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import math
import os
import re
import stat
import struct
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from enum import IntEnum
from pathlib import Path

import numpy as np

from fcbase.errors import ConfigError, ProtocolError
from protocol.clock import WallClock
from protocol.crc import mcrf4xx

__all__ = [
    "DEFAULT_MAX_AGE_S",
    "DEFAULT_MAX_AHEAD_S",
    "MAVLINK_EPOCH_UNIX",
    "MIN_PASSPHRASE_LEN",
    "RADIO_STATUS_ID",
    "TICKS_PER_SECOND",
    "SignatureResult",
    "Signer",
    "SigningCounters",
    "SigningKey",
    "SigningState",
    "Verifier",
    "default_state_path",
    "load_key",
    "timestamp_at",
]

log = logging.getLogger("protocol.signing")

MAVLINK_EPOCH_UNIX = 1_420_070_400
"""2015-01-01 00:00:00 UTC as a UNIX time, s: the origin of signing timestamps."""
TICKS_PER_SECOND = 100_000
"""Signing timestamps count 10 µs ticks."""
RADIO_STATUS_ID = 109
"""RADIO_STATUS: the message the spec suggests accepting unsigned (radios cannot sign)."""
MIN_PASSPHRASE_LEN = 16
"""Shortest passphrase accepted, characters. The key is plain SHA-256 of it (as MAVProxy
and QGC derive it, so it cannot be stretched), and one captured signed frame lets an
attacker test guesses offline at GPU speed: short passphrases fall in minutes."""
DEFAULT_MAX_AGE_S = 60.0
"""How far behind the local signing time a new stream may start, s (the spec's minute)."""
DEFAULT_MAX_AHEAD_S = 60.0
"""How far ahead of the local clock a signed timestamp may be, s (this project's limit:
the spec sets none, and one frame dated a day ahead would otherwise move the receiver's
signing clock by a day and lock out every peer whose clock is right)."""

_SIG_LEN = 13
_HDR = 10
_STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_MAX_TS = (1 << 48) - 1
_HEX_KEY = re.compile(rb"[0-9a-fA-F]{64}")
_TS = struct.Struct("<Q")


def timestamp_at(unix: float) -> int:
    """The signing timestamp (10 µs ticks since 2015-01-01 UTC) of UNIX time ``unix`` (s)."""
    return max(0, int((unix - MAVLINK_EPOCH_UNIX) * TICKS_PER_SECOND))


# --------------------------------------------------------------------------- the key


@dataclass(frozen=True, slots=True)
class SigningKey:
    """The 32-byte MAVLink 2 secret key. Its ``repr`` never shows the secret.

    Raises:
        ConfigError: not 32 bytes, or all zero (which SETUP_SIGNING uses to mean "off").
    """

    secret: bytes = field(repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes | bytearray) or len(self.secret) != 32:
            raise ConfigError("a MAVLink signing key is exactly 32 bytes")
        if not any(self.secret):
            raise ConfigError("an all-zero signing key means 'signing off' in MAVLink; refused")
        object.__setattr__(self, "secret", bytes(self.secret))

    @classmethod
    def from_hex(cls, text: str) -> SigningKey:
        """A key from 64 hexadecimal characters."""
        t = text.strip()
        if not _HEX_KEY.fullmatch(t.encode("ascii", errors="replace")):
            raise ConfigError("a hexadecimal signing key is 64 hex characters")
        return cls(bytes.fromhex(t))

    @classmethod
    def from_passphrase(cls, passphrase: str) -> SigningKey:
        """SHA-256 of the UTF-8 passphrase, as MAVProxy's ``signing setup`` and QGC do."""
        if not passphrase:
            raise ConfigError("empty signing passphrase")
        if len(passphrase) < MIN_PASSPHRASE_LEN:
            raise ConfigError(
                f"signing passphrase too short: {len(passphrase)} characters, at least "
                f"{MIN_PASSPHRASE_LEN} needed (better: a random key, `openssl rand -hex 32`)"
            )
        return cls(hashlib.sha256(passphrase.encode("utf-8")).digest())

    @property
    def fingerprint(self) -> str:
        """8 hex characters identifying the key in logs (SHA-256 of the key; not the key)."""
        return hashlib.sha256(self.secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint!r})"


def load_key(path: str | os.PathLike[str]) -> SigningKey:
    """Read a signing key file. Three forms, tried in this order:

    1. exactly 32 bytes: the raw key;
    2. 64 hexadecimal characters (surrounding whitespace and a newline allowed);
    3. otherwise one line of UTF-8 text, a passphrase: the key is SHA-256 of it (the
       line ending is not part of it), as MAVProxy's ``signing setup <passphrase>``.

    So a 32-character passphrase must end with a newline, or it is read as a raw key.
    A passphrase shorter than :data:`MIN_PASSPHRASE_LEN` characters is refused, and so is
    a key file that group or others may access in any way (mode bits 0o077): a key
    others can read is no secret.

    Raises:
        ConfigError: the file cannot be read, is accessible to group/others (the message
            says ``chmod 600 FILE``), or holds none of the three forms (the message names
            the file and never shows its content).
    """
    p = Path(path).expanduser()
    try:
        raw = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the signing key: {e.strerror or e}") from None
    if mode & 0o077:
        raise ConfigError(
            f"{p}: signing key file is accessible by group/others "
            f"(mode {stat.S_IMODE(mode):04o}); make it private: chmod 600 {p}"
        )
    try:
        if len(raw) == 32:
            return SigningKey(raw)
        if _HEX_KEY.fullmatch(raw.strip()):
            return SigningKey(bytes.fromhex(raw.strip().decode("ascii")))
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ConfigError(
                "expected 32 raw bytes, 64 hex characters or a passphrase line "
                f"(UTF-8), got {len(raw)} bytes that are none of these"
            ) from None
        lines = text.splitlines()
        if not lines or not lines[0]:
            raise ConfigError("empty key file (expected a key or a passphrase line)")
        if any(line.strip() for line in lines[1:]):
            raise ConfigError("a passphrase key file holds one line only")
        return SigningKey.from_passphrase(lines[0])
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None


# --------------------------------------------------------------------------- CRC fix-up


def _crc_flag_corrections() -> np.ndarray:
    """XOR to apply to a frame's CRC when its signed flag is set, by payload length.

    The MAVLink CRC (MCRF4XX) is affine over GF(2): for inputs of equal length,
    crc(a ^ d) = crc(a) ^ crc₀(d), crc₀ being the CRC with a zero seed. Setting the flag
    flips bit 0 of input byte 1 (the CRC input starts after the 0xFD marker and ends with
    the CRC_EXTRA byte, 9 + plen + 1 bytes), so the correction depends on plen only:
    crc₀ of d = 0x00 0x01 followed by 7 + plen + 1 zero bytes.
    """
    out = np.zeros(256, dtype=np.uint16)
    # payload length (unchanged), incompatibility flags (bit 0 flips), then the rest of
    # the header unchanged: compat flags, seq, sysid, compid, msgid (3 bytes)
    crc = mcrf4xx(bytes((0x00, 0x01)) + bytes(7), 0)
    for plen in range(256):
        out[plen] = mcrf4xx(b"\x00", crc)  # + the CRC_EXTRA position
        crc = mcrf4xx(b"\x00", crc)  # one more payload byte for the next length
    return out


_CRC_FIX = _crc_flag_corrections()
_CRC_FIX_LIST: list[int] = _CRC_FIX.tolist()
_SMALL_ROWS = 24  # below this many rows, per-row bytes work beats numpy's fixed costs


def _group_ranks(keys: np.ndarray) -> np.ndarray:
    """For each row, how many earlier rows have the same key (0 for the first)."""
    n = len(keys)
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    starts = np.ones(n, dtype=bool)
    starts[1:] = sk[1:] != sk[:-1]
    pos = np.arange(n)
    first = np.maximum.accumulate(np.where(starts, pos, 0))
    ranks = np.empty(n, dtype=np.int64)
    ranks[order] = pos - first
    return ranks


# --------------------------------------------------------------------------- signing


class Signer:
    """Signs outgoing MAVLink 2 frames with ``key`` on link ``link_id``.

    Args:
        key: the shared secret.
        link_id: the signature's link id (0..255), identifying this link to receivers.
        clock_unix: UNIX time source, s (``WallClock().unix`` by default).
        state: where the last timestamp is persisted (:class:`SigningState`); the signer
            starts above the timestamp saved there, so that after a restart its frames
            are newer than every frame it signed before, even if the clock went back.

    The timestamp of every frame is ``max(last + 1, now)``, so it increases strictly even
    when frames are signed faster than the 10 µs tick; :meth:`observe` moves it forward
    to a timestamp accepted from a peer (the spec's rule for systems without a clock).
    """

    def __init__(
        self,
        key: SigningKey,
        link_id: int = 0,
        clock_unix: Callable[[], float] | None = None,
        *,
        state: SigningState | None = None,
    ) -> None:
        if not 0 <= link_id <= 255:
            raise ConfigError(f"signing link id must be 0..255, got {link_id}")
        if state is not None and state.fingerprint != key.fingerprint:
            raise ConfigError("the signing state belongs to a different key")
        self.key = key
        self.link_id = int(link_id)
        self.clock_unix = clock_unix if clock_unix is not None else WallClock().unix
        self.state = state
        self.timestamp = state.signer_timestamp if state is not None else 0
        """The last timestamp used (or observed); the next frame gets a larger one."""
        self.floor = state.clock_timestamp if state is not None else 0
        """The clock reading restored at start: time is known to be at least this, even
        if the clock says less now (its own readings only, never a peer's timestamp, so
        a key holder cannot ratchet it forward across restarts)."""
        self.signed = 0
        """Frames signed so far."""
        self._secret = key.secret

    def now(self) -> int:
        """The current time as a signing timestamp (10 µs ticks since 2015)."""
        return timestamp_at(self.clock_unix())

    def trusted_now(self) -> int:
        """The clock, but never below the restored :attr:`floor` (what limits are measured
        from: unlike :meth:`local_timestamp`, peers' timestamps do not move it)."""
        return max(self.now(), self.floor)

    def local_timestamp(self) -> int:
        """This side's idea of the current signing time: ``max(now, last used)``."""
        return max(self.now(), self.timestamp)

    def observe(self, timestamp: int) -> None:
        """Never sign with a timestamp at or below ``timestamp`` (a peer's, accepted)."""
        if timestamp > self.timestamp:
            self.timestamp = min(int(timestamp), _MAX_TS)
            if self.state is not None:
                self.state.note_signer(self.timestamp, self.trusted_now())

    def _take(self, count: int) -> int:
        """Reserve ``count`` consecutive timestamps; return the first."""
        now = self.now()
        first = max(self.timestamp + 1, now)
        if first + count - 1 > _MAX_TS:  # pragma: no cover - the year 2104
            raise ProtocolError("MAVLink signing timestamp exhausted")
        self.timestamp = first + count - 1
        if self.state is not None:
            self.state.note_signer(self.timestamp, max(now, self.floor))
        return first

    def sign(self, frame: bytes | bytearray | memoryview) -> bytes:
        """The signed version of one unsigned MAVLink 2 ``frame`` (flag set, CRC fixed,
        13 bytes appended).

        Raises:
            ProtocolError: not a single complete, unsigned MAVLink 2 frame.
        """
        buf = bytearray(frame)
        n = len(buf)
        if n < _HDR + 2 or buf[0] != _STX_V2:
            raise ProtocolError("only MAVLink 2 frames can be signed")
        plen = buf[1]
        if buf[2] & _IFLAG_SIGNED:
            raise ProtocolError("frame is already signed")
        if n != _HDR + plen + 2:
            raise ProtocolError(f"not one frame: {n} bytes for a {plen}-byte payload")
        self.signed += 1
        return self._sign_checked(buf, self._take(1))

    def _sign_checked(self, buf: bytearray, ts: int) -> bytes:
        """Sign ``buf`` (one whole unsigned MAVLink 2 frame, already validated) with ``ts``."""
        n = len(buf)
        buf[2] |= _IFLAG_SIGNED
        crc = (buf[n - 2] | (buf[n - 1] << 8)) ^ _CRC_FIX_LIST[buf[1]]
        buf[n - 2] = crc & 0xFF
        buf[n - 1] = crc >> 8
        buf.append(self.link_id)
        buf += _TS.pack(ts)[:6]
        buf += hashlib.sha256(self._secret + buf).digest()[:6]
        return bytes(buf)

    def sign_rows(
        self,
        data: np.ndarray,
        length: np.ndarray,
        channels: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sign n unsigned MAVLink 2 frames held as rows (frame i is ``data[i, :length[i]]``).

        Args:
            data: (n, W) uint8 frames, as in :class:`protocol.codec.PacketBatch`.
            length: (n,) frame lengths.
            channels: (n,) integer key of the receiver-side stream of each row. Rows with
                equal keys get successive timestamps, distinct keys may share one. The
                default, each row's sender ``(system, component)``, is always safe; pass
                e.g. the destination vehicle index when every row goes to a different
                receiver, so that one batch costs one timestamp tick, not n.

        Returns:
            ``(data, length)``: (n, W + 13) signed frames and their lengths (+ 13).

        The header and CRC fix-up are vectorised; SHA-256 runs once per row.
        """
        n = data.shape[0]
        length = np.asarray(length, dtype=np.int64)
        if 0 < n <= _SMALL_ROWS:
            return self._sign_few(data, length, channels), length + _SIG_LEN
        out = np.zeros((n, data.shape[1] + _SIG_LEN), dtype=np.uint8)
        out[:, : data.shape[1]] = data
        if n == 0:
            return out, length + _SIG_LEN
        if np.any(out[:, 0] != _STX_V2) or np.any(out[:, 2] & _IFLAG_SIGNED):
            raise ProtocolError("sign_rows needs unsigned MAVLink 2 frames")
        plen = out[:, 1].astype(np.int64)
        if np.any(length != _HDR + plen + 2):
            raise ProtocolError("sign_rows: a row's length does not match its payload length")
        rows = np.arange(n)
        out[:, 2] |= _IFLAG_SIGNED
        c0, c1 = length - 2, length - 1
        crc = (out[rows, c0].astype(np.uint16) | (out[rows, c1].astype(np.uint16) << 8)) ^ (
            _CRC_FIX[plen]
        )
        out[rows, c0] = (crc & 0xFF).astype(np.uint8)
        out[rows, c1] = (crc >> 8).astype(np.uint8)
        if channels is None:
            keys = out[:, 5].astype(np.int64) << 8 | out[:, 6]
        else:
            keys = np.broadcast_to(np.asarray(channels, dtype=np.int64), (n,))
        ranks = _group_ranks(keys)
        ts = self._take(int(ranks.max()) + 1) + ranks
        out[rows, length] = self.link_id
        tsb = ts.astype("<u8").view(np.uint8).reshape(n, 8)[:, :6]
        for j in range(6):
            out[rows, length + 1 + j] = tsb[:, j]
        signed_len = length + 7
        secret = self._secret
        flat = out.tobytes()
        w = out.shape[1]
        sigs = b"".join(
            hashlib.sha256(secret + flat[i * w : i * w + e]).digest()[:6]
            for i, e in enumerate(signed_len.tolist())
        )
        sig = np.frombuffer(sigs, dtype=np.uint8).reshape(n, 6)
        for j in range(6):
            out[rows, signed_len + j] = sig[:, j]
        self.signed += n
        return out, length + _SIG_LEN

    def _sign_few(
        self, data: np.ndarray, length: np.ndarray, channels: np.ndarray | None
    ) -> np.ndarray:
        """:meth:`sign_rows` for a few rows: plain bytes, one row at a time."""
        n, w = data.shape
        flat = data.tobytes()
        lens = length.tolist()
        frames = [bytearray(flat[i * w : i * w + e]) for i, e in enumerate(lens)]
        for f, e in zip(frames, lens, strict=True):
            if e < _HDR + 2 or f[0] != _STX_V2 or f[2] & _IFLAG_SIGNED or e != _HDR + f[1] + 2:
                raise ProtocolError("sign_rows needs whole unsigned MAVLink 2 frames")
        if channels is None:
            keys = [(f[5] << 8) | f[6] for f in frames]
        else:
            keys = np.broadcast_to(np.asarray(channels, dtype=np.int64), (n,)).tolist()
        seen: dict[int, int] = {}
        ranks = []
        for key in keys:
            r = seen.get(key, 0)
            seen[key] = r + 1
            ranks.append(r)
        first = self._take(max(seen.values()))
        out = np.zeros((n, w + _SIG_LEN), dtype=np.uint8)
        for i, (f, e, r) in enumerate(zip(frames, lens, ranks, strict=True)):
            out[i, : e + _SIG_LEN] = np.frombuffer(self._sign_checked(f, first + r), np.uint8)
        self.signed += n
        return out


# --------------------------------------------------------------------------- verifying


class SignatureResult(IntEnum):
    """What :meth:`Verifier.check` found in a signed frame."""

    ACCEPTED = 0
    BAD_SIGNATURE = 1
    """Wrong key, a tampered frame, or not a signed frame at all."""
    REPLAYED = 2
    """Timestamp not above the last one accepted on its stream (a replay or a reorder)."""
    STALE = 3
    """A new stream whose timestamp is further behind the local time than ``max_age``."""
    FUTURE = 4
    """Dated more than ``max_ahead`` beyond the local clock (refused, stream unchanged)."""


@dataclass(slots=True)
class SigningCounters:
    """What a :class:`Verifier` has decided. Every frame it saw is counted exactly once."""

    accepted: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0
    future: int = 0
    """Good signatures dated more than ``max_ahead`` beyond the local clock."""
    unsigned_accepted: int = 0
    """Unsigned frames let through (``allow_unsigned`` or an allowed message id)."""
    unsigned_rejected: int = 0

    @property
    def rejected(self) -> int:
        return (
            self.bad_signature + self.replayed + self.stale + self.future + self.unsigned_rejected
        )

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Verifier:
    """Checks MAVLink 2 signatures and replay protection; the policy of a signing link.

    Args:
        key: the shared secret.
        allow_unsigned: accept unsigned frames too (counted in ``unsigned_accepted``);
            a migration aid, off by default.
        allow_unsigned_ids: message ids accepted unsigned even so, e.g.
            ``{RADIO_STATUS_ID}`` for a radio that injects its own status.
        signer: this side's :class:`Signer`: its timestamp is the local time that a new
            stream is compared with, and every accepted timestamp advances it (the spec's
            rule). Without one, ``clock_unix`` and the highest accepted timestamp are.
        clock_unix: UNIX time source, s, when there is no ``signer``.
        max_age: how far behind the local time a new stream's first timestamp may be, s.
        max_ahead: how far a signed timestamp may be ahead of the local *clock* (not of
            the followed signing time, so repeated frames cannot ratchet it), s. Frames
            beyond are refused as ``FUTURE`` and change nothing; so an accepted frame
            moves the local signing time by at most ``max_ahead`` past the clock. None
            disables the limit (only for a node with no clock at all, which must follow
            its peers' timestamps). Keep it at most ``max_age``: then a peer on the right
            clock never looks stale, however far ahead the local time was followed.
        state: a :class:`SigningState` that restores each stream's last accepted
            timestamp at start and records every accepted one, so that frames accepted
            before a restart are replays after it.

    Use it as ``Decoder(signing=verifier)``. It is also a plain hook,
    ``verifier(frame, src_system, src_component) -> bool``, for
    ``Decoder(verify_signature=verifier)`` (signed frames only; unsigned pass). Stream
    state is per verifier: one per link. A stream's timestamp is only updated by a frame
    whose signature is good and whose timestamp is within the limits, so forged frames
    cannot lock a stream out. (pymavlink updates the stream before it checks the
    signature, and has no forward limit.)

    What each sender (system id) had rejected and accepted is kept in ``by_source``
    (at most 256 entries) for :meth:`explain`.
    """

    def __init__(
        self,
        key: SigningKey,
        *,
        allow_unsigned: bool = False,
        allow_unsigned_ids: Iterable[int] = (),
        signer: Signer | None = None,
        clock_unix: Callable[[], float] | None = None,
        max_age: float = DEFAULT_MAX_AGE_S,
        max_ahead: float | None = DEFAULT_MAX_AHEAD_S,
        state: SigningState | None = None,
    ) -> None:
        if signer is not None and signer.key != key:
            raise ConfigError("the verifier's signer uses a different key")
        if state is not None and state.fingerprint != key.fingerprint:
            raise ConfigError("the signing state belongs to a different key")
        for name, value in (("max_age", max_age), ("max_ahead", max_ahead)):
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"signing {name} must be a finite number >= 0 s, got {value}")
        self.key = key
        self.allow_unsigned = bool(allow_unsigned)
        self.allow_unsigned_ids = frozenset(int(i) for i in allow_unsigned_ids)
        self.signer = signer
        self.clock_unix = clock_unix if clock_unix is not None else WallClock().unix
        self.max_age_ticks = int(max_age * TICKS_PER_SECOND)
        self.max_ahead = max_ahead
        self.max_ahead_ticks = None if max_ahead is None else int(max_ahead * TICKS_PER_SECOND)
        self.state = state
        self.counters = SigningCounters()
        self.streams: dict[tuple[int, int, int], int] = (
            dict(state.streams) if state is not None else {}
        )
        """Last accepted timestamp per (src_system, src_component, link_id)."""
        self._floor = state.clock_timestamp if state is not None else 0
        self.by_source: dict[int, list[int]] = {}
        """Per sender system id: counts [accepted, bad signature, replayed or stale,
        future, unsigned rejected]."""
        self._highest = 0
        self._secret = key.secret

    def local_timestamp(self) -> int:
        """The local signing time that new streams are compared with."""
        if self.signer is not None:
            return self.signer.local_timestamp()
        return max(timestamp_at(self.clock_unix()), self._highest)

    def clock_timestamp(self) -> int:
        """The local *clock* as a signing timestamp (what ``max_ahead`` is measured from),
        never below the timestamp restored from a :class:`SigningState`."""
        if self.signer is not None:
            return self.signer.trusted_now()
        return max(timestamp_at(self.clock_unix()), self._floor)

    def _source(self, src_system: int, kind: int) -> None:
        counts = self.by_source.get(src_system)
        if counts is None:
            counts = self.by_source[src_system] = [0, 0, 0, 0, 0]
        counts[kind] += 1

    def check(
        self, frame: bytes | bytearray | memoryview, src_system: int, src_component: int
    ) -> SignatureResult:
        """Verify one complete signed frame (from its 0xFD through its 13-byte signature)."""
        c = self.counters
        b = bytes(frame)
        if len(b) < _HDR + 2 + _SIG_LEN or not b[2] & _IFLAG_SIGNED:
            c.bad_signature += 1
            self._source(src_system, 1)
            return SignatureResult.BAD_SIGNATURE
        expect = hashlib.sha256(self._secret + b[:-6]).digest()[:6]
        if not hmac.compare_digest(expect, b[-6:]):
            c.bad_signature += 1
            self._source(src_system, 1)
            return SignatureResult.BAD_SIGNATURE
        link_id = b[-13]
        ts = int.from_bytes(b[-12:-6], "little")
        stream = (src_system, src_component, link_id)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                c.replayed += 1
                self._source(src_system, 2)
                return SignatureResult.REPLAYED
        elif ts + self.max_age_ticks < self.local_timestamp():
            c.stale += 1
            self._source(src_system, 2)
            return SignatureResult.STALE
        ahead = self.max_ahead_ticks
        if ahead is not None and ts > self.clock_timestamp() + ahead:
            c.future += 1
            self._source(src_system, 3)
            return SignatureResult.FUTURE
        self.streams[stream] = ts
        if self.signer is not None:
            self.signer.observe(ts)
        elif ts > self._highest:
            self._highest = ts
        if self.state is not None:
            self.state.note_stream(stream, ts)
        c.accepted += 1
        self._source(src_system, 0)
        return SignatureResult.ACCEPTED

    def accept_unsigned(self, msgid: int, src_system: int, src_component: int) -> bool:
        """Whether an unsigned frame of ``msgid`` is let through (and count it)."""
        if self.allow_unsigned or msgid in self.allow_unsigned_ids:
            self.counters.unsigned_accepted += 1
            return True
        self.counters.unsigned_rejected += 1
        self._source(src_system, 4)
        return False

    def explain(self, src_system: int, who: str | None = None) -> str | None:
        """Why frames from ``src_system`` are being refused, as one sentence, or None.

        ``who`` names the sender in the sentence (default ``"system N"``), e.g.
        ``"frames from vehicle 3 fail the signature check: wrong key?"``. Only the
        largest kind of rejection is named; None when nothing from it was refused, or
        when more of its frames were accepted than refused (then signing is not what
        keeps it out: a link that reorders frames makes a few replays, for instance).
        """
        counts = self.by_source.get(src_system)
        if counts is None or not any(counts[1:]) or counts[0] > sum(counts[1:]):
            return None  # nothing refused, or mostly accepted (e.g. a few reordered frames)
        name = who if who is not None else f"system {src_system}"
        kind = max(range(1, 5), key=lambda i: counts[i])
        if kind == 1:
            return f"frames from {name} fail the signature check: wrong key?"
        if kind == 4:
            return (
                f"frames from {name} are unsigned but signing is required here: "
                f"signing off on {name}?"
            )
        if kind == 3:
            return (
                f"signed frames from {name} are dated more than {self.max_ahead:g} s ahead of "
                f"this clock and refused: its clock is ahead (or the frames are forged "
                f"by a key holder)?"
            )
        return (
            f"signed frames from {name} are not newer than frames already accepted "
            f"(replays, or its signing clock went back)?"
        )

    def explanations(self) -> list[str]:
        """:meth:`explain` for every sender that had frames refused, by system id."""
        out = [self.explain(sysid) for sysid in sorted(self.by_source)]
        return [t for t in out if t is not None]

    def __call__(
        self, frame: bytes | bytearray | memoryview, src_system: int, src_component: int
    ) -> bool:
        return self.check(frame, src_system, src_component) is SignatureResult.ACCEPTED

    def forget_streams(self) -> None:
        """Drop the replay state (e.g. after a deliberate key or peer change)."""
        self.streams.clear()
        if self.state is not None:
            self.state.forget_streams()


# --------------------------------------------------------------------------- persistence


def default_state_path(key_path: str | os.PathLike[str], role: str) -> Path:
    """Where a process of ``role`` (e.g. ``"gcs"``, ``"sitl"``) keeps the signing state of
    the key in ``key_path``: beside the key, ``<key file>.<role>-state.json``. One file
    per role, so that two processes sharing a key never overwrite each other's state."""
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", role):
        raise ConfigError(f"signing state role must be 1-32 of [A-Za-z0-9_-], got {role!r}")
    p = Path(key_path).expanduser()
    return p.with_name(f"{p.name}.{role}-state.json")


_STATE_VERSION = 1
_MAX_STREAMS = 4096


class SigningState:
    """The signing timestamps of one key that must survive a restart, in a JSON file.

    It holds the signer's last timestamp, the last reading of the local clock (a floor
    for the forward limit when the clock comes back wrong), and, per stream
    ``(system, component, link)``,
    the last timestamp accepted from it (merged over all the process's verifiers of this
    key with ``max``: one stream is one sender's monotonic clock). :class:`Signer` and
    :class:`Verifier` given ``state=`` restore from it and record into it.

    Args:
        path: the state file (see :func:`default_state_path`). A missing file is a
            fresh start; one written for another key is ignored with a warning.
        key: the key the state belongs to (its fingerprint is stored, not the key).
        save_every: at most one write per this many seconds of ``clock`` (the spec asks
            for at least one a minute), s; :meth:`save` writes at once (call it at exit).
        clock: monotonic time source, s (``WallClock().now`` by default).
        fsync: also flush each write to the disk before the rename. Off by default: it
            cost 8-16 ms per write on this project's CI machine, a stall of the receive
            loop; without it a crash of the process never loses a write (the rename is
            atomic), a power cut may lose the last few seconds.

    Writes are atomic (a temporary file in the same directory, rename), mode 0600.
    A write that fails is logged once and counted in ``save_errors``; it never raises
    into the receive or send path.

    Raises:
        ConfigError: the file exists but cannot be read or is not a valid state file
            (the message names it and says to delete it to start fresh).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        key: SigningKey,
        *,
        save_every: float = 1.0,
        clock: Callable[[], float] | None = None,
        fsync: bool = False,
    ) -> None:
        if not (math.isfinite(save_every) and save_every >= 0):
            raise ConfigError(f"save_every must be a finite number >= 0 s, got {save_every}")
        self.path = Path(path).expanduser()
        self.fingerprint = key.fingerprint
        self.save_every = float(save_every)
        self.fsync = bool(fsync)
        self._clock = clock if clock is not None else WallClock().now
        self.signer_timestamp = 0
        self.clock_timestamp = 0
        self.streams: dict[tuple[int, int, int], int] = {}
        self.saves = 0
        self.save_errors = 0
        self._dirty = False
        self._last_save = -math.inf
        self._load()

    def _load(self) -> None:
        p = self.path
        try:
            text = p.read_text("utf-8")
        except FileNotFoundError:
            return
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"{p}: cannot read the signing state: {e}") from None
        fix = f"delete {p} to start without it (reopens the replay window once)"
        try:
            doc = json.loads(text)
            if not isinstance(doc, dict) or doc.get("version") != _STATE_VERSION:
                raise ValueError("not a version-1 signing state")
            if doc.get("key") != self.fingerprint:
                log.warning("%s: signing state of another key (%s), ignored", p, doc.get("key"))
                return
            signer = doc["timestamp"]
            clock = doc["clock"]
            streams = doc["streams"]
            for v in (signer, clock):
                if not isinstance(v, int) or not 0 <= v <= _MAX_TS:
                    raise ValueError("bad timestamp")
            if not isinstance(streams, dict):
                raise ValueError("bad streams")
            out: dict[tuple[int, int, int], int] = {}
            for k, ts in streams.items():
                parts = tuple(int(x) for x in k.split(","))
                if len(parts) != 3 or not all(0 <= x <= 255 for x in parts):
                    raise ValueError(f"bad stream {k!r}")
                if not isinstance(ts, int) or not 0 <= ts <= _MAX_TS:
                    raise ValueError(f"bad timestamp of stream {k!r}")
                out[parts] = ts  # type: ignore[index]
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{p}: invalid signing state ({e}); {fix}") from None
        self.signer_timestamp = signer
        self.clock_timestamp = clock
        self.streams = out

    def note_signer(self, timestamp: int, clock: int = 0) -> None:
        """Record the signer's last timestamp and the clock reading (as a signing
        timestamp) that went with it (saved within ``save_every``)."""
        self.clock_timestamp = max(self.clock_timestamp, clock)
        if timestamp > self.signer_timestamp:
            self.signer_timestamp = timestamp
            self._dirty = True
            self.maybe_save()

    def note_stream(self, stream: tuple[int, int, int], timestamp: int) -> None:
        """Record a timestamp accepted on ``stream`` (saved within ``save_every``)."""
        if timestamp > self.streams.get(stream, -1):
            self.streams[stream] = timestamp
            if len(self.streams) > _MAX_STREAMS:  # drop the oldest: it falls back to max_age
                del self.streams[min(self.streams, key=self.streams.__getitem__)]
            self._dirty = True
            self.maybe_save()

    def forget_streams(self) -> None:
        self.streams.clear()
        self._dirty = True

    def maybe_save(self) -> None:
        """Write the file if something changed and the last write is ``save_every`` old."""
        if self._dirty and self._clock() - self._last_save >= self.save_every:
            self.save()

    def save(self) -> bool:
        """Write the state now (atomically). False if the write failed (logged, counted)."""
        self._last_save = self._clock()
        doc = {
            "version": _STATE_VERSION,
            "key": self.fingerprint,
            "timestamp": self.signer_timestamp,
            "clock": self.clock_timestamp,
            "streams": {f"{s},{c},{k}": ts for (s, c, k), ts in sorted(self.streams.items())},
        }
        data = (json.dumps(doc, separators=(",", ":")) + "\n").encode()
        tmp: str | None = None
        try:
            fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", dir=self.path.parent)
            with os.fdopen(fd, "wb") as f:  # mkstemp creates it 0600
                f.write(data)
                if self.fsync:
                    f.flush()
                    os.fsync(f.fileno())
            os.replace(tmp, self.path)
            tmp = None
        except OSError as e:
            self.save_errors += 1
            if self.save_errors == 1:
                log.warning(
                    "%s: cannot save the signing state (%s): a restart would reopen the "
                    "replay window",
                    self.path,
                    e.strerror or e,
                )
            return False
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
        self._dirty = False
        self.saves += 1
        return True

    def close(self) -> None:
        """Save what has not been saved yet (call when the process stops)."""
        if self._dirty:
            self.save()
