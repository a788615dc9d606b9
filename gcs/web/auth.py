"""The operator's bearer token: where it comes from and how a request is checked.

The token is read from a file (its first line; ``--http-token-file``), else from
``$FORMATION_HTTP_TOKEN``; with neither, a random one is made and written, mode 600, to
``RUN_DIR/http-token`` (its path is logged, never the token). Every operator action
(upload, HOLD, resume) needs ``Authorization: Bearer <token>``, compared in constant time.
"""

from __future__ import annotations

import hmac
import logging
import os
import secrets
import stat
from collections.abc import Mapping
from pathlib import Path

from fcbase.errors import ConfigError

log = logging.getLogger("gcs.web")

TOKEN_ENV = "FORMATION_HTTP_TOKEN"
TOKEN_FILE = "http-token"
"""The generated token's file name in the run directory."""
MIN_TOKEN_CHARS = 16


def resolve_token(
    token_file: str | os.PathLike[str] | None,
    run_dir: str | os.PathLike[str] | None,
    env: Mapping[str, str] | None = None,
) -> tuple[str, str]:
    """(token, where it came from) for the operator actions (see the module docstring)."""
    env = os.environ if env is None else env
    if token_file is not None:
        path = Path(token_file)
        try:
            mode = path.stat().st_mode
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read the HTTP token file {path}: {exc}") from None
        if mode & (stat.S_IRGRP | stat.S_IROTH):
            log.warning("HTTP token file %s is readable by others: chmod 600 it", path)
        token = lines[0].strip() if lines else ""
        where = str(path)
    elif env.get(TOKEN_ENV):
        token, where = env[TOKEN_ENV].strip(), f"${TOKEN_ENV}"
    else:
        path = Path(run_dir if run_dir is not None else ".") / TOKEN_FILE
        token = secrets.token_urlsafe(24)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(token + "\n")
            path.chmod(0o600)
        except OSError as exc:
            raise ConfigError(f"cannot write the HTTP token file {path}: {exc}") from None
        where = str(path)
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ConfigError(
            f"the HTTP token from {where} must be at least {MIN_TOKEN_CHARS} characters "
            "without spaces (e.g. `python -c 'import secrets; print(secrets.token_urlsafe())'`)"
        )
    return token, where


def bearer_ok(header: str | None, token: str) -> bool:
    """``header`` (an Authorization header) carries ``token``; constant-time compare."""
    if not header or not header.startswith("Bearer "):
        return False
    given = header[len("Bearer ") :].strip().encode("utf-8", "replace")
    return hmac.compare_digest(given, token.encode("utf-8"))
