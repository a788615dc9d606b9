"""Which retained mission time is in force *now*: the supervisor's signed attestation.

A retained mission or start message has no age limit (an agent restarted mid-flight must
take the one in force), so on its own it cannot tell the mission time of this flight from
a signed message of an earlier flight of the same mission that someone with write access
to the broker recorded and retained again. The supervisor (``gcs serve --agents
--supervisor-key FILE``, or ``python -m gcs.agent.start --supervisor-key FILE``) therefore
also publishes, retained and at QoS 1 on ``formation/<fleet>/agents/in_force``, every
:data:`IN_FORCE_EVERY` s and at once whenever the mission in force changes::

    {"version": 1, "sha256": HEX, "mission_tag": "xxxxxxxx", "t0_unix": S, "sent_unix": S}

signed with its Ed25519 key: "the mission of this body sha256 (and tag), with mission time
0 at ``t0_unix``, is in force as of ``sent_unix``". An agent with ``--supervisor-keys``
that has no mission time yet takes a retained mission message only when it holds an
attestation (:class:`InForceGate`) that verifies, names the same ``sha256`` and
``t0_unix``, and is fresh: ``sent_unix`` at most ``max_age`` (default
:data:`IN_FORCE_MAX_AGE`, three refresh periods) behind its clock and at most
``SWITCH_MAX_AHEAD`` ahead; a start message likewise by ``mission_tag`` and ``t0_unix``.
Until then it waits, engaged but not flying, and says why (its status' ``start_waiting``):
a supervisor that is down attests nothing, so a new agent does not start then, while
agents that took their mission time already fly on.

An agent that has its mission time goes on checking the attestations: one newer than
every one it verified before, fresh, that names neither the mission it flies nor the one a
switch it acknowledged is about to bring, nor (sent by the switch time) the one it flew
before its last switch, says the mission it flies is *superseded*
(:meth:`InForceGate.supersedes`): it was given a mission time that is no longer in force
(an old message and attestation retained again by a forger, within ``max_age`` of a
switch; or a switch it applied that the supervisor cancelled). The agent then holds and
takes the mission time in force as an agent new to the flight does (docs/agents.md).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
from collections import Counter
from dataclasses import dataclass

from gcs.agent.mission_msg import (
    SWITCH_MAX_AHEAD,
    MissionRefusedError,
    _fields,
    _load,
    _seal,
    check_sealed,
)
from gcs.service.signed import unsigned_body
from gcs.service.taskgroup import raise_lost_cancellation

log = logging.getLogger("gcs.agent")

IN_FORCE_VERSION = 1
IN_FORCE_EVERY = 2.0
"""Seconds (of the agents' time base) between two attestations of the supervisor."""
IN_FORCE_MAX_AGE = 3 * IN_FORCE_EVERY
"""An agent takes an attestation at most this old: two refreshes may be lost."""
MAX_IN_FORCE_BYTES = 4096

_FIELDS = {
    "version": int,
    "sha256": str,
    "mission_tag": str,
    "t0_unix": float,
    "sent_unix": float,
}


SWITCH_EDGE = 1e-3
"""Seconds an attestation of the mission flown before a switch may be dated past the switch
time and still be of that mission (the supervisor attests the old one only before the
switch time, :meth:`gcs.agent.supervisor.AgentSupervisor._announce`; this covers rounding
of its clock mapping)."""


def in_force_topic(fleet: str) -> str:
    return f"formation/{fleet}/agents/in_force"


@dataclass(frozen=True)
class InForce:
    """The mission (body ``sha256``, payload ``tag``) with mission time 0 at ``t0_unix``
    is in force as of ``sent_unix`` (all on the agents' shared time base)."""

    sha256: str
    tag: int
    t0_unix: float
    sent_unix: float

    def encode(self, key) -> bytes:
        return _seal(
            {
                "version": IN_FORCE_VERSION,
                "sha256": self.sha256,
                "mission_tag": f"{self.tag:08x}",
                "t0_unix": self.t0_unix,
                "sent_unix": self.sent_unix,
            },
            key,
        )


@dataclass(frozen=True)
class Flown:
    """A mission an agent flies (or flew) from mission time 0 at ``t0_unix``: body
    ``sha256`` (None: taken from a start message, known by its ``tag`` only)."""

    sha256: str | None
    tag: int
    t0_unix: float

    def named_by(self, att: InForce) -> bool:
        same = att.sha256 == self.sha256 if self.sha256 is not None else att.tag == self.tag
        return same and abs(att.t0_unix - self.t0_unix) <= 1e-6

    def describe(self) -> str:
        what = f"mission {self.sha256[:16]}…" if self.sha256 else f"mission tag {self.tag:08x}"
        return f"{what} with mission time 0 at {self.t0_unix:.3f}"


def decode_in_force(data: bytes) -> InForce:
    """The attestation in ``data`` (its signature line set aside: :func:`check_sealed`);
    :class:`MissionRefusedError` (``malformed``) if it is not one."""
    if len(data) > MAX_IN_FORCE_BYTES:
        raise MissionRefusedError("malformed", f"{len(data)} bytes, at most {MAX_IN_FORCE_BYTES}")
    d = _fields(_load(unsigned_body(data)), _FIELDS, IN_FORCE_VERSION)
    t0, sent = float(d["t0_unix"]), float(d["sent_unix"])
    if not (math.isfinite(t0) and math.isfinite(sent)):
        raise MissionRefusedError("malformed", "t0_unix or sent_unix is not finite")
    sha, tag = d["sha256"], d["mission_tag"]
    if len(sha) != 64 or len(tag) != 8 or not _hex(sha + tag):
        raise MissionRefusedError("malformed", "sha256 or mission_tag is not hexadecimal")
    if int(tag, 16) != int(sha[:8], 16):
        raise MissionRefusedError("malformed", "mission_tag is not the start of sha256")
    return InForce(sha, int(tag, 16), t0, sent)


def _hex(s: str) -> bool:
    return all(c in "0123456789abcdef" for c in s)


class InForceGate:
    """An agent's check of the supervisor's attestations (``keys``: its raw Ed25519 public
    keys; none: nothing is asked of the retained messages, the broker's ACL alone guards
    them). It keeps the newest that verified; :meth:`why_not` says whether a retained
    mission time is attested in force now. Refusals counted by kind in ``refused``."""

    def __init__(self, vehicle: int, keys: tuple[bytes, ...], max_age: float = IN_FORCE_MAX_AGE):
        if not (math.isfinite(max_age) and max_age > 0):
            raise ValueError(f"in-force max age {max_age!r}: expected a finite number > 0")
        self.vehicle = vehicle
        self.keys = keys
        self.max_age = max_age
        self.newest: InForce | None = None
        self.refused: Counter[str] = Counter()
        self.accepted = 0

    @property
    def required(self) -> bool:
        return bool(self.keys)

    def check(self, data: bytes) -> InForce:
        """Take the attestation ``data`` if it is the supervisor's and newer than the one
        held, else :class:`MissionRefusedError` (``malformed``, ``unsigned``,
        ``bad_signature``, ``replay``; counted). Freshness is judged when it is used."""
        try:
            att = decode_in_force(data)
            check_sealed(data, self.keys)
            if self.newest is not None and att.sent_unix < self.newest.sent_unix:
                raise MissionRefusedError(
                    "replay",
                    f"attestation sent {att.sent_unix:.6f}, older than the one held "
                    f"({self.newest.sent_unix:.6f})",
                )
        except MissionRefusedError as err:
            self.refused[err.kind] += 1
            log.warning("agent %d: refused an in-force attestation (%s)", self.vehicle, err)
            raise
        self.newest = att
        self.accepted += 1
        return att

    def fresh(self, att: InForce, now_unix: float) -> bool:
        """Whether ``att`` is at most ``max_age`` old at ``now_unix`` and not ahead by more
        than ``SWITCH_MAX_AHEAD``."""
        age = now_unix - att.sent_unix
        return -SWITCH_MAX_AHEAD <= age <= self.max_age

    def supersedes(
        self,
        att: InForce,
        before: InForce | None,
        now_unix: float,
        flown: list[Flown],
        pending: Flown | None = None,
    ) -> str | None:
        """Why the newest mission of ``flown`` (oldest first: the missions flown, each
        until the next one's ``t0_unix``) is no longer in force, given ``att``, just
        verified (:meth:`check`), and ``before``, the newest verified until then; None if
        it still is, as far as ``att`` says. ``pending``: the mission of a switch
        acknowledged and not applied yet.

        Only an attestation newer than ``before`` and fresh decides (a replayed older one
        was refused by :meth:`check`; a stale one may be a supervisor that has stopped).
        It is consistent with ``flown`` when it names the mission flown now, the pending
        switch's (the supervisor applied it a tick before this agent), or a mission flown
        before a switch and was sent by that switch's time (a late attestation of it)."""
        if not self.required or not flown:
            return None
        if before is not None and att.sent_unix <= before.sent_unix:
            return None
        if not self.fresh(att, now_unix):
            return None
        if flown[-1].named_by(att) or (pending is not None and pending.named_by(att)):
            return None
        for was, nxt in itertools.pairwise(flown):
            if was.named_by(att) and att.sent_unix <= nxt.t0_unix + SWITCH_EDGE:
                return None
        return (
            f"the supervisor attests mission {att.sha256[:16]}… with mission time 0 at "
            f"{att.t0_unix:.3f} in force as of {att.sent_unix:.3f} (newer than every "
            f"attestation verified before), not the {flown[-1].describe()} flown"
        )

    def why_not(self, now_unix: float, t0_unix: float, *, sha256=None, tag=None) -> str | None:
        """None if the mission time 0 ``t0_unix`` of the mission ``sha256`` (a mission
        message) or ``tag`` (a start message) is attested in force at ``now_unix``, else
        why not (for the agent's status and log)."""
        if not self.required:
            return None
        att = self.newest
        if att is None:
            return (
                "no attestation from the supervisor that the retained mission time is in "
                "force: is the supervisor running (with --supervisor-key)?"
            )
        age = now_unix - att.sent_unix
        if age > self.max_age or age < -SWITCH_MAX_AHEAD:
            return (
                f"the supervisor's newest attestation was sent {age:+.1f} s from now (taken "
                f"within {self.max_age:g} s, at most {SWITCH_MAX_AHEAD:g} s ahead): is the "
                "supervisor running? waiting for a fresh one"
            )
        same = att.t0_unix == t0_unix and (
            att.sha256 == sha256 if sha256 is not None else att.tag == tag
        )
        if not same:
            return (
                f"the retained mission time 0 at {t0_unix:.3f} is not the one the supervisor "
                f"attests in force ({att.t0_unix:.3f}, mission {att.sha256[:16]}…): an old "
                "message retained again? waiting for the one in force"
            )
        return None


async def publish_in_force(client, fleet: str, key, what, sent_unix: float) -> None:
    """Publish the signed attestation that ``what`` = ``(sha256, tag, t0_unix)`` is in
    force as of ``sent_unix`` (retained, QoS 1, within 5 s)."""
    sha, tag, t0 = what
    data = InForce(sha, tag, t0, sent_unix).encode(key)
    async with asyncio.timeout(5.0):
        await client.publish(in_force_topic(fleet), data, qos=1, retain=True)


async def attest(client, fleet: str, key, what, clock, wire_now, until: float, every=None):
    """Attest ``what`` = ``(sha256, tag, t0_unix)`` in force every ``every`` s of
    ``clock`` (default :data:`IN_FORCE_EVERY`) until ``wire_now()`` (the time base) passes
    ``until``, then clear the retained attestation (``python -m gcs.agent.start``)."""
    every = IN_FORCE_EVERY if every is None else every
    last = -math.inf
    while (now := float(wire_now())) <= until:
        raise_lost_cancellation()  # Ctrl-C must end it, also when a publish swallowed it
        last = max(now, last + 1e-6)
        await publish_in_force(client, fleet, key, what, last)
        await clock.sleep(every)
    async with asyncio.timeout(5.0):
        await client.publish(in_force_topic(fleet), b"", qos=1, retain=True)
