"""A mission upload checked and handed to the service: the one path of MQTT and HTTP.

:class:`MissionIntake` takes the bytes of an upload, whichever socket they came over
(:class:`gcs.service.mqtt.MqttBridge`, :mod:`gcs.web`), and answers with the ack: size
(``max_upload_bytes``), signature (when operator keys are set), UTF-8, then parsing,
checks and compiling in the validation worker (:mod:`gcs.service.validator`, a child
process with a time bound), then :meth:`FormationService.switch_mission`. An invalid
upload changes nothing; every refusal is counted by kind in ``uploads`` and named in the
ack's ``errors`` (each ``file:line: key.path: message``, at most :data:`MAX_ACK_ERRORS`).
"""

from __future__ import annotations

import hashlib
import logging
from collections import Counter

from fcbase.errors import ConfigError, MissionError
from gcs.mission import FlightConstraints
from gcs.service.validator import UploadValidator

log = logging.getLogger("gcs.mqtt")

MAX_ACK_ERRORS = 50
"""Errors listed in one ack (a 1000-vehicle upload has thousands)."""


class MissionIntake:
    """Checks uploads for ``service`` (a :class:`gcs.service.service.FormationService`).

    ``start()`` (blocking, about a second: run it in a thread) starts the validation
    worker and ``close()`` stops it; ``await handle(...)`` never raises for bad content.
    """

    @classmethod
    def from_settings(cls, service, settings, via: str) -> MissionIntake:
        """The intake of a front end whose ``settings`` carry the upload fields
        (max_upload_bytes, upload_timeout, allow_disconnected, upload_keys)."""
        return cls(
            service,
            max_upload_bytes=settings.max_upload_bytes,
            upload_timeout=settings.upload_timeout,
            allow_disconnected=settings.allow_disconnected,
            upload_keys=settings.upload_keys,
            via=via,
        )

    def __init__(
        self,
        service,
        *,
        max_upload_bytes: int,
        upload_timeout: float,
        allow_disconnected: bool = False,
        upload_keys: tuple[bytes, ...] = (),
        via: str = "MQTT",
    ) -> None:
        self.svc = service
        self.max_upload_bytes = max_upload_bytes
        self.allow_disconnected = allow_disconnected
        self.upload_keys = upload_keys
        self.via = via
        self.uploads: Counter[str] = Counter()
        """Uploads by outcome: ``accepted`` or the kind of refusal (``too_large``,
        ``not_utf8``, ``unsigned``, ``bad_signature``, ``invalid``, ``fleet``)."""
        self.validator = UploadValidator(upload_timeout)

    def start(self) -> None:
        self.validator.start()

    def close(self) -> None:
        self.validator.close()

    def _refuse(self, base: dict, kind: str, errors: list[str]) -> dict:
        self.uploads[kind] += 1
        if len(errors) > MAX_ACK_ERRORS:  # the ack stays small whatever the upload was
            more = len(errors) - MAX_ACK_ERRORS
            errors = [*errors[:MAX_ACK_ERRORS], f"... and {more} more error(s)"]
        log.warning(
            "refused mission upload via %s (%s): %s", self.via, kind, errors[0] if errors else ""
        )
        return base | {"errors": errors, "reason": kind}

    async def handle(
        self, data: bytes | None, source: str, *, digest: str | None = None, size: int | None = None
    ) -> dict:
        """Check an uploaded mission and hand it to the service; the ack. ``source`` names
        the upload in its errors (a topic, a file name).

        ``data`` None: the upload of ``size`` bytes (hash ``digest``) was over the cap and
        not kept."""
        size = len(data) if data is not None else size
        if digest is None:
            digest = hashlib.sha256(data).hexdigest()
        base = {"sha256": digest, "accepted": False, "mission": None, "errors": []}
        cap = self.max_upload_bytes
        if data is None or size > cap:
            return self._refuse(
                base,
                "too_large",
                [f"{source}:0: (file): the upload is {size} bytes; at most {cap} are accepted"],
            )
        if self.upload_keys:
            from gcs.service.signed import SignatureError, verify_upload

            try:
                data = verify_upload(data, self.upload_keys)
            except SignatureError as err:
                return self._refuse(base, err.kind, [f"{source}:0: (file): {err}"])
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = data.count(b"\n", 0, exc.start) + 1
            return self._refuse(
                base,
                "not_utf8",
                [
                    f"{source}:{line}: (file): the upload is not UTF-8 text (byte "
                    f"0x{data[exc.start]:02x} at offset {exc.start})"
                ],
            )
        # None: a supervisor of agents still waiting for its first mission
        flying = None if self.svc.scenario is None else FlightConstraints.of(self.svc.scenario)
        try:
            sc = await self.validator.validate(
                text, source, allow_disconnected=self.allow_disconnected, flying=flying
            )
        except MissionError as err:
            return self._refuse(base, "invalid", list(err.issues))
        try:
            at = self.svc.switch_mission(sc, text)
        except ConfigError as err:
            return self._refuse(base | {"mission": sc.name}, "fleet", [f"{source}:0: fleet: {err}"])
        self.uploads["accepted"] += 1
        log.info("accepted mission %s via %s", sc.name, self.via)
        return base | {"accepted": True, "mission": sc.name, "effective_at_s": at}
