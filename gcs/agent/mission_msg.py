"""The supervisor's mission message to the agents, and the agents' check of it.

``gcs serve --agents`` (:mod:`gcs.agent.supervisor`) publishes, retained and at QoS 1 on
``formation/<fleet>/agents/mission``, one JSON object::

    {"version": 2, "mission": NAME, "mission_tag": "xxxxxxxx", "sha256": HEX,
     "t0_unix": S, "sent_unix": S, "text": YAML}

``text`` is the mission exactly as it was accepted (an operator's signature line, if the
upload carried one, included); ``sha256`` and ``mission_tag`` are of its *body*, the text
without that line (:func:`gcs.service.signed.unsigned_body`), so an agent started with the
unsigned file and one given the signed upload fly the same tag. ``t0_unix`` is mission
time 0 on the agents' shared time base (docs/agents.md, clocks): every agent applies the
mission at the same mission time, whenever it hears the message. ``sent_unix`` is when
the supervisor issued it (on the same time base, after every message it issued before).
With a supervisor key (``gcs serve --agents --supervisor-key FILE``) the JSON is followed
by the uploads' Ed25519 signature line (:mod:`gcs.service.signed`), as the switches are:
``t0_unix`` is then the supervisor's word, not the broker's.

An agent checks what it hears (:class:`MissionGate`), in order: size, JSON and field types
(``malformed``), the hashes against the text (``hash``: a message altered on the way), the
supervisor's signature when the agent has ``--supervisor-keys`` (``unsigned``,
``bad_signature``) and then that it is not older than the newest one it took (``replay``),
the operator's signature when the agent was given keys (``unsigned``, ``bad_signature``), and
that the mission is the one it flies (``other_mission``: same body, byte for byte). A
refusal is counted by kind, logged with what to do, and kept in the agent's status
(``mission_error``); nothing else changes.

With ``--supervisor-keys`` an agent with no mission time yet then also waits for the
supervisor's attestation that this mission time is in force (:mod:`gcs.agent.in_force`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections import Counter
from dataclasses import dataclass

from fcbase.errors import FormationError
from gcs.agent.auth import ReplayMarks
from gcs.agent.payload import mission_tag
from gcs.service.signed import SignatureError, sign_upload, unsigned_body, verify_upload

log = logging.getLogger("gcs.agent")

VERSION = 2
MAX_MESSAGE_BYTES = 1 << 20
"""Largest mission message taken (a 256 KiB upload as JSON text, with room)."""

_FIELDS = {
    "version": int,
    "mission": str,
    "mission_tag": str,
    "sha256": str,
    "t0_unix": float,
    "sent_unix": float,
    "text": str,
}


def mission_topic(fleet: str) -> str:
    return f"formation/{fleet}/agents/mission"


class MissionRefusedError(FormationError, ValueError):
    """A mission message an agent does not apply; ``kind`` names why."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def body_sha256(text: str) -> str:
    """SHA-256 (hex) of a mission text without its signature line."""
    return hashlib.sha256(unsigned_body(text.encode())).hexdigest()


def body_tag(text: str) -> int:
    """The payloads' mission tag of a mission text, signature line or not."""
    return mission_tag(unsigned_body(text.encode()).decode())


def check_sealed(data: bytes, keys: tuple[bytes, ...], who: str = "the supervisor") -> None:
    """:class:`MissionRefusedError` (``unsigned``, ``bad_signature``) unless ``data`` ends
    with a signature line that verifies against one of ``keys`` (none: nothing asked)."""
    if keys:
        try:
            verify_upload(data, keys)
        except SignatureError as err:
            raise MissionRefusedError(err.kind, f"not signed by {who}'s key: {err}") from None


@dataclass(frozen=True)
class MissionMessage:
    name: str
    text: str
    t0_unix: float
    sent_unix: float = 0.0

    @property
    def sha256(self) -> str:
        return body_sha256(self.text)

    @property
    def tag(self) -> int:
        return body_tag(self.text)

    def encode(self, key=None) -> bytes:
        """The retained message, signed with the supervisor's Ed25519 ``key`` if given."""
        return _seal(
            {
                "version": VERSION,
                "mission": self.name,
                "mission_tag": f"{self.tag:08x}",
                "sha256": self.sha256,
                "t0_unix": self.t0_unix,
                "sent_unix": self.sent_unix,
                "text": self.text,
            },
            key,
        )


def decode_mission(data: bytes) -> MissionMessage:
    """The message in ``data`` (a signature line, if any, set aside: :func:`check_sealed`);
    :class:`MissionRefusedError` (``malformed``, ``hash``) if it is not one, or its hashes
    do not match its text."""
    d = _fields(_load(unsigned_body(data) if len(data) <= MAX_MESSAGE_BYTES else data), _FIELDS)
    if not (math.isfinite(float(d["t0_unix"])) and math.isfinite(float(d["sent_unix"]))):
        raise MissionRefusedError("malformed", "t0_unix or sent_unix is not finite")
    msg = MissionMessage(d["mission"], d["text"], float(d["t0_unix"]), float(d["sent_unix"]))
    if d["sha256"] != msg.sha256 or d["mission_tag"] != f"{msg.tag:08x}":
        raise MissionRefusedError("hash", "its sha256 or mission_tag is not of its text")
    return msg


class MissionGate:
    """An agent's check of the mission messages it hears, for the mission ``own_text``
    it flies; ``keys`` (raw Ed25519 operator keys): only signed missions are taken;
    ``supervisor_keys``: only messages the supervisor signed, none older than the newest
    taken (``marks``, :class:`gcs.agent.auth.ReplayMarks`: its ``mission`` stream)."""

    def __init__(
        self,
        vehicle: int,
        own_text: str,
        keys: tuple[bytes, ...] = (),
        supervisor_keys: tuple[bytes, ...] = (),
        marks: ReplayMarks | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.own_sha = body_sha256(own_text)
        self.next_sha: str | None = None
        """The mission of a switch acknowledged and not yet applied: its retained message
        (the supervisor's, at the switch time) may come a tick before the agent's own."""
        self.keys = keys
        self.supervisor_keys = supervisor_keys
        self.marks = ReplayMarks("") if marks is None else marks
        self.refused: Counter[str] = Counter()
        self.accepted = 0
        self.last_error: str | None = None

    def check(self, data: bytes) -> MissionMessage:
        """The message if the agent applies it, else :class:`MissionRefusedError` (counted)."""
        try:
            msg = decode_mission(data)
            check_sealed(data, self.supervisor_keys)
            # the same retained message again (a reconnect) is taken; an older one is not
            newest = self.marks.get("mission")
            if self.supervisor_keys and msg.sent_unix < newest:
                raise MissionRefusedError(
                    "replay",
                    f"the mission message {msg.name!r} sent {msg.sent_unix:.6f} is older than "
                    f"one already taken ({newest:.6f})",
                )
            if self.keys:
                try:
                    verify_upload(msg.text.encode(), self.keys)
                except SignatureError as err:
                    raise MissionRefusedError(err.kind, str(err)) from None
            if msg.sha256 not in (self.own_sha, self.next_sha):
                raise MissionRefusedError(
                    "other_mission",
                    f"the supervisor's mission {msg.name!r} (sha256 {msg.sha256[:16]}…) is "
                    f"not the one this agent flies (sha256 {self.own_sha[:16]}…): start the "
                    "agent with the same mission file as the supervisor",
                )
        except MissionRefusedError as err:
            self.refused[err.kind] += 1
            self.last_error = f"{err.kind}: {err}"
            log.error("agent %d: refused the supervisor's mission (%s)", self.vehicle, err)
            raise
        if self.supervisor_keys:
            self.marks.advance("mission", msg.sent_unix)
        self.accepted += 1
        self.last_error = None
        return msg


# -- the in-flight mission switch ------------------------------------------------------
#
# The supervisor publishes, at QoS 1 and not retained, on ``formation/<fleet>/agents/switch``
# either a *switch* (the mission to fly from mission time ``apply_at_s`` of the mission
# flown, ``from_sha256``, on) or a *cancel* of one; every agent answers a switch on
# ``formation/<fleet>/agents/<id>/switch_ack`` (QoS 1) with ``{"switch_id", "vehicle",
# "ok", "error"}`` if it is ready by ``ack_by_s`` (else it does not take it); with its own
# key (``gcs agent --agent-key FILE``) also ``"sent_unix"``, signed (:func:`encode_ack`;
# the supervisor's check is ``AgentSupervisor._ack_authentic``). An agent
# that acknowledged applies the switch at ``apply_at_s`` unless a cancel of that
# ``switch_id`` reached it first (docs/agents.md, switching in flight).
#
# Both carry ``sent_unix``, when the supervisor issued them on the shared time base
# (strictly increasing over its messages), and with a supervisor key (``gcs serve
# --agents --supervisor-key FILE``) the mission uploads' Ed25519 signature line
# (:mod:`gcs.service.signed`) over the JSON. An agent (:class:`SwitchGate`) takes one only
# if it verifies against ``--supervisor-keys`` (when given), is at most ``max_age`` old
# and not ahead of its clock by more than ``max_ahead`` (``stale``), and is newer than
# every switch message it took before (``replay``): the MAVLink signing's stream rule.

SWITCH_VERSION = 2
SWITCH_FIELDS = {
    "version": int,
    "kind": str,
    "switch_id": str,
    "sent_unix": float,
    "mission": str,
    "mission_tag": str,
    "sha256": str,
    "from_sha256": str,
    "apply_at_s": float,
    "ack_by_s": float,
    "text": str,
}
CANCEL_FIELDS = {"version": int, "kind": str, "switch_id": str, "sent_unix": float}
MAX_ACK_BYTES = 4096
SWITCH_MAX_AGE = 10.0
"""Oldest switch message (s, by its ``sent_unix``) an agent takes: a switch's whole
exchange (ack window, cancel window) fits in a few seconds."""
SWITCH_MAX_AHEAD = 2.0
"""A switch message dated further ahead of the agent's clock is refused (the clocks agree
to milliseconds, docs/agents.md; one dated far ahead would lock out the supervisor's
next ones under the replay rule)."""


def switch_topic(fleet: str) -> str:
    return f"formation/{fleet}/agents/switch"


def switch_ack_topic(fleet: str, vehicle: int | str) -> str:
    return f"formation/{fleet}/agents/{vehicle}/switch_ack"


def _seal(d: dict, key) -> bytes:
    """The JSON of ``d``, signed with the Ed25519 private ``key`` (None: unsigned)."""
    data = json.dumps(d, allow_nan=False).encode()
    return data if key is None else sign_upload(data, key)


@dataclass(frozen=True)
class SwitchMessage:
    """Fly ``text`` from mission time ``apply_at_s`` of the mission ``from_sha256`` on;
    taken only by an agent ready to acknowledge it by mission time ``ack_by_s``.
    ``sent_unix``: when the supervisor issued it (shared time base)."""

    switch_id: str
    name: str
    text: str
    from_sha256: str
    apply_at_s: float
    ack_by_s: float
    sent_unix: float = 0.0

    @property
    def sha256(self) -> str:
        return body_sha256(self.text)

    @property
    def tag(self) -> int:
        return body_tag(self.text)

    def encode(self, key=None) -> bytes:
        """The wire message, signed with the supervisor's Ed25519 ``key`` if given."""
        return _seal(
            {
                "version": SWITCH_VERSION,
                "kind": "switch",
                "switch_id": self.switch_id,
                "sent_unix": self.sent_unix,
                "mission": self.name,
                "mission_tag": f"{self.tag:08x}",
                "sha256": self.sha256,
                "from_sha256": self.from_sha256,
                "apply_at_s": self.apply_at_s,
                "ack_by_s": self.ack_by_s,
                "text": self.text,
            },
            key,
        )


@dataclass(frozen=True)
class CancelMessage:
    switch_id: str
    sent_unix: float = 0.0

    def encode(self, key=None) -> bytes:
        return _seal(
            {
                "version": SWITCH_VERSION,
                "kind": "cancel",
                "switch_id": self.switch_id,
                "sent_unix": self.sent_unix,
            },
            key,
        )


def _load(data: bytes) -> object:
    """The JSON value of a message of at most MAX_MESSAGE_BYTES (``malformed`` if not)."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MissionRefusedError("malformed", f"{len(data)} bytes, at most {MAX_MESSAGE_BYTES}")
    try:
        return json.loads(data.decode())
    except (UnicodeDecodeError, ValueError) as err:
        raise MissionRefusedError("malformed", f"not JSON ({err})") from None


def _fields(d: object, fields: dict, version: int = VERSION) -> dict:
    """``d`` if it is a dict of exactly ``fields`` (name: type), of ``version``."""
    if not isinstance(d, dict) or set(d) != set(fields):
        got = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise MissionRefusedError("malformed", f"expected the keys {sorted(fields)}, got {got}")
    for key, kind in fields.items():
        v = d[key]
        want = (int, float) if kind is float else (kind,)
        if isinstance(v, bool) or not isinstance(v, want):
            raise MissionRefusedError(
                "malformed", f"{key}: expected {kind.__name__}, got {v!r:.40}"
            )
    if d["version"] != version:
        raise MissionRefusedError("malformed", f"version {d['version']}, expected {version}")
    return d


def decode_switch(data: bytes) -> SwitchMessage | CancelMessage:
    """The switch or cancel in ``data`` (a signature line, if any, set aside: see
    :class:`SwitchGate`); :class:`MissionRefusedError` (``malformed``, ``hash``) if it is
    neither, or a switch's hashes do not match its text."""
    d = _load(unsigned_body(data) if len(data) <= MAX_MESSAGE_BYTES else data)
    kind = d.get("kind") if isinstance(d, dict) else None
    if kind == "cancel":
        d = _fields(d, CANCEL_FIELDS, SWITCH_VERSION)
        sent = float(d["sent_unix"])
        if not math.isfinite(sent):
            raise MissionRefusedError("malformed", "sent_unix is not finite")
        return CancelMessage(d["switch_id"], sent)
    if kind != "switch":
        raise MissionRefusedError("malformed", f"kind {kind!r:.40}: expected 'switch' or 'cancel'")
    d = _fields(d, SWITCH_FIELDS, SWITCH_VERSION)
    apply_at, ack_by, sent = float(d["apply_at_s"]), float(d["ack_by_s"]), float(d["sent_unix"])
    if not math.isfinite(sent):
        raise MissionRefusedError("malformed", "sent_unix is not finite")
    if not math.isfinite(apply_at) or apply_at < 0:
        raise MissionRefusedError("malformed", f"apply_at_s {apply_at!r} is not a mission time")
    if not math.isfinite(ack_by) or ack_by > apply_at:
        raise MissionRefusedError("malformed", f"ack_by_s {ack_by!r} is not before apply_at_s")
    msg = SwitchMessage(
        d["switch_id"], d["mission"], d["text"], d["from_sha256"], apply_at, ack_by, sent
    )
    if d["sha256"] != msg.sha256 or d["mission_tag"] != f"{msg.tag:08x}":
        raise MissionRefusedError("hash", "its sha256 or mission_tag is not of its text")
    return msg


class SwitchGate:
    """An agent's check of the switch and cancel messages it hears, before their content:
    decoded (``malformed``, ``hash``), signed by one of the supervisor's ``keys`` (raw
    Ed25519 public keys; none: not asked, the broker's ACL alone protects the topic:
    ``unsigned``, ``bad_signature``), fresh (``stale``: ``sent_unix`` more than
    ``max_age`` behind the agent's clock or ``max_ahead`` ahead of it) and newer than
    every one taken before (``replay``; only a message that passed the signature moves
    that mark, so forgeries cannot lock the supervisor out). Refusals are counted by kind
    in the agent's :class:`MissionGate` ``gate`` (its ``mission_refused``, and
    ``mission_error`` the newest) and logged."""

    def __init__(
        self,
        gate: MissionGate,
        keys: tuple[bytes, ...] = (),
        max_age: float = SWITCH_MAX_AGE,
        max_ahead: float = SWITCH_MAX_AHEAD,
    ) -> None:
        self.gate = gate
        self.keys = keys
        self.max_age = max_age
        self.max_ahead = max_ahead
        self.marks = gate.marks
        """``sent_unix`` of the newest message taken: its ``switch`` stream (kept across a
        restart with a state file, :class:`gcs.agent.auth.ReplayMarks`)."""
        self.accepted = 0

    @property
    def newest(self) -> float:
        return self.marks.get("switch")

    def check(self, data: bytes, now_unix: float) -> SwitchMessage | CancelMessage:
        """The message if it is the supervisor's and fresh at ``now_unix`` (the agent's
        clock on the shared time base), else :class:`MissionRefusedError` (counted)."""
        try:
            msg = decode_switch(data)
            check_sealed(data, self.keys)
            age = now_unix - msg.sent_unix
            if age > self.max_age or age < -self.max_ahead:
                raise MissionRefusedError(
                    "stale",
                    f"{type(msg).__name__} {msg.switch_id} was sent {age:+.3f} s from now "
                    f"(taken within {self.max_age:g} s, at most {self.max_ahead:g} s ahead)",
                )
            if msg.sent_unix <= self.newest:
                raise MissionRefusedError(
                    "replay",
                    f"{type(msg).__name__} {msg.switch_id} (sent {msg.sent_unix:.6f}) is not "
                    f"newer than one already taken ({self.newest:.6f})",
                )
        except MissionRefusedError as err:
            self.gate.refused[err.kind] += 1
            self.gate.last_error = f"{err.kind}: {err}"
            log.error("agent %d: refused a switch message (%s)", self.gate.vehicle, err)
            raise
        self.marks.advance("switch", msg.sent_unix)
        self.accepted += 1
        return msg


def check_switch(gate: MissionGate, msg: SwitchMessage) -> None:
    """An agent's check of a switch against the mission it flies (``gate``): the
    operator's signature when the agent has keys (``unsigned``, ``bad_signature``), and
    that it switches *from* the agent's mission (``other_mission``). Counted as a refusal."""
    try:
        if gate.keys:
            try:
                verify_upload(msg.text.encode(), gate.keys)
            except SignatureError as err:
                raise MissionRefusedError(err.kind, str(err)) from None
        if msg.from_sha256 != gate.own_sha:
            raise MissionRefusedError(
                "other_mission",
                f"the switch {msg.switch_id} is from the mission sha256 {msg.from_sha256[:16]}…, "
                f"not the one this agent flies (sha256 {gate.own_sha[:16]}…)",
            )
    except MissionRefusedError as err:
        gate.refused[err.kind] += 1
        gate.last_error = f"{err.kind}: {err}"
        log.error("agent %d: refused the supervisor's switch (%s)", gate.vehicle, err)
        raise


def encode_ack(
    switch_id: str, vehicle: int, error: str | None, key=None, sent_unix: float = 0.0
) -> bytes:
    """An agent's answer to a switch; with the agent's Ed25519 ``key`` (``gcs agent
    --agent-key FILE``) it also carries ``sent_unix`` (strictly increasing per agent) and is
    signed, so the supervisor (``--agent-keys DIR``) can tell it from a forgery."""
    d = {"switch_id": switch_id, "vehicle": vehicle, "ok": error is None, "error": error}
    if key is None:
        return json.dumps(d).encode()
    return _seal({**d, "sent_unix": sent_unix}, key)


_ACK_KEYS = {"switch_id", "vehicle", "ok", "error"}


def decode_ack(data: bytes) -> dict:
    """An agent's switch ack (a signature line, if any, set aside: the supervisor checks
    it); :class:`MissionRefusedError` (``malformed``) if not one."""
    if len(data) > MAX_ACK_BYTES:
        raise MissionRefusedError("malformed", f"{len(data)} bytes, at most {MAX_ACK_BYTES}")
    try:
        d = json.loads(unsigned_body(data).decode())
    except (UnicodeDecodeError, ValueError) as err:
        raise MissionRefusedError("malformed", f"not JSON ({err})") from None
    ok = (
        isinstance(d, dict)
        and set(d) in (_ACK_KEYS, _ACK_KEYS | {"sent_unix"})
        and isinstance(d["switch_id"], str)
        and isinstance(d["vehicle"], int)
        and not isinstance(d["vehicle"], bool)
        and isinstance(d["ok"], bool)
        and (d["error"] is None or isinstance(d["error"], str))
        and _finite(d.get("sent_unix", 0.0))
    )
    if not ok:
        raise MissionRefusedError("malformed", f"not a switch ack: {str(d)[:80]}")
    return d


def _finite(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


# -- the retained start message (``python -m gcs.agent.start``) ---------------------------
#
# ``{"t0_unix": S, "mission_tag": "xxxxxxxx"}`` on ``formation/<fleet>/agents/start``; with
# the supervisor's key (``--supervisor-key FILE``) also ``"sent_unix"`` and the signature
# line, and an agent with ``--supervisor-keys`` takes only such a one, not older than the
# newest it took (its ``start`` mark).

MAX_START_BYTES = 4096


def encode_start(t0_unix: float, tag: int, key=None, sent_unix: float = 0.0) -> bytes:
    d = {"t0_unix": t0_unix, "mission_tag": f"{tag:08x}"}
    if key is None:
        return json.dumps(d, allow_nan=False).encode()
    return _seal({**d, "sent_unix": sent_unix}, key)


def check_start(
    data: bytes, tag: int, keys: tuple[bytes, ...] = (), marks: ReplayMarks | None = None
) -> float:
    """``t0_unix`` of the start message ``data`` for the mission ``tag``, else
    :class:`MissionRefusedError`: ``malformed``, ``unsigned``, ``bad_signature`` (with
    ``keys``: the supervisor's), ``replay`` (with keys: older than ``marks``' ``start``),
    ``other_mission``. Taken with keys, the mark moves up to its ``sent_unix``."""
    if len(data) > MAX_START_BYTES:
        raise MissionRefusedError("malformed", f"{len(data)} bytes, at most {MAX_START_BYTES}")
    try:
        d = json.loads(unsigned_body(data).decode())
        t0 = float(d["t0_unix"])
        got = int(str(d["mission_tag"]), 16)
        sent = float(d.get("sent_unix", 0.0))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, AttributeError):
        raise MissionRefusedError("malformed", "not a start message") from None
    if not (math.isfinite(t0) and math.isfinite(sent)):
        raise MissionRefusedError("malformed", "t0_unix or sent_unix is not finite")
    check_sealed(data, keys)
    if keys and marks is not None and sent < marks.get("start"):
        raise MissionRefusedError(
            "replay", f"sent {sent:.6f}, older than one already taken ({marks.get('start'):.6f})"
        )
    if got != tag:
        raise MissionRefusedError("other_mission", f"mission tag {got:08x}, not {tag:08x}")
    if keys and marks is not None:
        marks.advance("start", sent)
    return t0
