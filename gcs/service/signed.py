"""Signed mission uploads: an Ed25519 signature over the YAML, carried in its last line.

A signed upload is the mission YAML followed by one comment line::

    # formation-signature: ed25519 <key id> <base64 signature>

The signature covers every byte before that line; the key id is the first 16 hex digits
of the SHA-256 of the raw 32-byte public key. Being a comment, a signed file is still a
valid mission for ``gcs check`` and for a daemon that does not ask for signatures. A
daemon started with ``--upload-keys DIR`` accepts only uploads signed by one of the
operator public keys in DIR, so a broker account alone cannot command a fleet. Signing
does not stop a replay of an older signed mission by someone who can publish: the ack and
the broker's ACL (docs/mqtt.md) are what limit that.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import re
import stat
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from fcbase.errors import ConfigError, FormationError

MARKER = b"# formation-signature: ed25519 "
_TRAILER = re.compile(
    rb"\n# formation-signature: ed25519 ([0-9a-f]{16}) ([A-Za-z0-9+/=]+)[ \t]*\n?\Z"
)


class SignatureError(FormationError, ValueError):
    """An upload is unsigned, or its signature does not verify; ``kind`` names which."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


def key_id(public_raw: bytes) -> str:
    return hashlib.sha256(public_raw).hexdigest()[:16]


def _raw(public: Ed25519PublicKey) -> bytes:
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def load_private_key(path: str | os.PathLike[str]) -> Ed25519PrivateKey:
    """An unencrypted PEM (PKCS#8) Ed25519 private key that only its owner may read."""
    p = Path(path)
    try:
        if p.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ConfigError(f"signing key {p} is readable by others: chmod 600 it")
        key = serialization.load_pem_private_key(p.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"cannot load the Ed25519 signing key {p}: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{p} is not an Ed25519 private key")
    return key


def load_public_key(f: Path) -> bytes:
    """The raw Ed25519 public key of one PEM file (a ConfigError naming the file if it
    cannot be read or is no Ed25519 public key)."""
    try:
        key = serialization.load_pem_public_key(f.read_bytes())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot load the public key {f}: {exc}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(f"{f} is not an Ed25519 public key")
    return _raw(key)


def load_public_keys(directory: str | os.PathLike[str]) -> tuple[bytes, ...]:
    """The raw operator public keys of every ``*.pub`` / ``*.pem`` (PEM) file in a directory."""
    d = Path(directory)
    if not d.is_dir():
        raise ConfigError(f"--upload-keys {d}: not a directory")
    keys = [load_public_key(f) for f in sorted([*d.glob("*.pub"), *d.glob("*.pem")])]
    if not keys:
        raise ConfigError(f"--upload-keys {d}: no *.pub or *.pem public key in it")
    return tuple(keys)


def sign_upload(data: bytes, key: Ed25519PrivateKey) -> bytes:
    """``data`` with the signature line appended (a trailing newline is added if missing)."""
    if _TRAILER.search(data):
        raise ConfigError("the mission already ends with a formation-signature line")
    body = data if data.endswith(b"\n") else data + b"\n"
    signature = base64.b64encode(key.sign(body))
    kid = key_id(_raw(key.public_key())).encode()
    return body + MARKER + kid + b" " + signature + b"\n"


def unsigned_body(data: bytes) -> bytes:
    """``data`` without its signature line, if it has one (what the signature covers)."""
    m = _TRAILER.search(data)
    return data if m is None else data[: m.start() + 1]


def verify_upload(data: bytes, keys: tuple[bytes, ...]) -> bytes:
    """``data`` if its signature line verifies against one of ``keys``; else SignatureError."""
    m = _TRAILER.search(data)
    if m is None:
        raise SignatureError(
            "unsigned", "the upload is not signed (this daemon takes only signed uploads)"
        )
    body = data[: m.start() + 1]
    kid = m.group(1).decode()
    try:
        signature = base64.b64decode(m.group(2), validate=True)
    except binascii.Error:
        raise SignatureError("bad_signature", "the signature is not base64") from None
    for raw in keys:
        if key_id(raw) != kid:
            continue
        try:
            Ed25519PublicKey.from_public_bytes(raw).verify(signature, body)
        except InvalidSignature:
            raise SignatureError(
                "bad_signature", f"the signature of key {kid} does not verify"
            ) from None
        return data
    raise SignatureError("bad_signature", f"key {kid} is not an operator key of this daemon")
