"""The live view's command-line options (``gcs serve`` and ``gcs demo``): argparse only,
so ``--help`` stays fast; the server itself is imported when ``--http`` is given."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_http_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--http",
        metavar="HOST:PORT",
        help="serve the live operator view (page, live data, HOLD/resume/upload) on "
        "HOST:PORT, e.g. 127.0.0.1:8765 (default: off)",
    )
    p.add_argument(
        "--http-token-file",
        metavar="FILE",
        help="the operator token for the view's actions (first line; or "
        "$FORMATION_HTTP_TOKEN; default: a new one in RUN_DIR/http-token)",
    )


def http_companions(args: argparse.Namespace, run_dir: Path) -> tuple:
    """``ServiceOptions.companions`` for ``--http`` (empty without it); prints the URL."""
    if not getattr(args, "http", None):
        return ()
    from gcs.service.mqtt import DEFAULT_MAX_UPLOAD_BYTES, DEFAULT_UPLOAD_TIMEOUT
    from gcs.web.auth import resolve_token
    from gcs.web.server import WebSettings, parse_http

    host, port = parse_http(args.http)
    token, where = resolve_token(args.http_token_file, run_dir)
    keys = ()
    if getattr(args, "upload_keys", None):
        from gcs.service.signed import load_public_keys

        keys = load_public_keys(args.upload_keys)
    s = WebSettings(
        host,
        port,
        token,
        max_upload_bytes=getattr(args, "max_upload_bytes", None) or DEFAULT_MAX_UPLOAD_BYTES,
        upload_timeout=getattr(args, "upload_timeout", None) or DEFAULT_UPLOAD_TIMEOUT,
        allow_disconnected=bool(getattr(args, "allow_disconnected", False)),
        upload_keys=keys,
    )
    shown = f"[{host}]" if ":" in host else host
    print(f"live view: http://{shown}:{port}/ (operator token in {where})", flush=True)
    return (s.companion(),)
