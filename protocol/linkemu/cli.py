"""Command line of the link emulator: ``python -m protocol.linkemu``.

Thin: parse arguments, configure logging, build the configuration, ``asyncio.run``.
Flags override the configuration file; without ``--config`` they are the configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fcbase.errors import ConfigError, FormationError

log = logging.getLogger("protocol.linkemu")


def _number(kind: str, lo: float, hi: float = math.inf, *, integer: bool = False):
    def parse(text: str) -> float | int:
        try:
            value: float | int = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not (lo <= value <= hi) or (isinstance(value, float) and math.isnan(value)):
            bound = f"in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f">= {lo:g}"
            raise argparse.ArgumentTypeError(f"expected {kind} {bound}, got {text!r}")
        return value

    return parse


def _outage(text: str) -> tuple[int | None, float, float]:
    """``K:START:END`` (sim seconds) → (link or None for every link, start, end)."""
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        link = None if parts[0] in ("all", "*") else int(parts[0])
        start, end = float(parts[1]), float(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LINK:START:END (LINK a number or 'all', times in s), got {text!r}"
        ) from None
    if link is not None and link < 1:
        raise argparse.ArgumentTypeError(f"links are numbered from 1, got {text!r}")
    if not (0 <= start < end and math.isfinite(end)):
        raise argparse.ArgumentTypeError(f"expected 0 <= START < END, got {text!r}")
    return link, start, end


EPILOG = """examples:
  python -m protocol.linkemu --links 6 --delay-ms 80 --jitter-ms 20 --loss 0.05
  python -m protocol.linkemu --config docker/linkemu.yaml --speed 3
  python -m protocol.linkemu --links 6 --outage all:30:35 --json stats.json
  python -m protocol.linkemu --config my.yaml --check       # validate and print, then exit"""
"""The examples at the end of --help."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m protocol.linkemu",
        description=textwrap.fill(
            "UDP link emulator between simulated vehicles and the ground station: "
            "per-direction delay, jitter, loss, duplication, reordering and outages "
            "(docs/linkemu.md). Options override the --config file.",
            79,
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", help="YAML configuration (docs/linkemu.md)")
    add = p.add_argument
    add(
        "--links",
        metavar="N",
        type=_number("a link count", 1, 1000, integer=True),
        help="number of links, one per vehicle (default 1)",
    )
    add(
        "--vehicle-host",
        metavar="HOST",
        help="address the vehicle-side sockets bind (default 127.0.0.1)",
    )
    add(
        "--vehicle-port",
        metavar="P",
        type=_number("a port", 0, 65535, integer=True),
        help="vehicle k sends to P + k - 1 (default 14540; 0: a free port per link)",
    )
    add("--gcs-host", metavar="HOST", help="ground station host (default 127.0.0.1)")
    add(
        "--gcs-port",
        metavar="Q",
        type=_number("a port", 1, 65535, integer=True),
        help="link k forwards to Q + k - 1 (default 14640)",
    )
    add(
        "--delay-ms", metavar="D", type=_number("a delay", 0), help="constant delay D ms, both ways"
    )
    add(
        "--uplink-delay-ms",
        metavar="D",
        type=_number("a delay", 0),
        help="constant uplink delay (GCS → vehicle), ms",
    )
    add(
        "--jitter-ms",
        metavar="J",
        type=_number("a jitter", 0),
        help="extra delay drawn from U[0, J] ms, both ways",
    )
    add(
        "--loss",
        metavar="P",
        type=_number("a probability", 0, 1),
        help="drop each packet with probability P, both ways",
    )
    add(
        "--outage",
        type=_outage,
        action="append",
        default=[],
        metavar="K:START:END",
        help="drop everything on link K (or 'all') during [START, END) sim seconds; repeatable",
    )
    add(
        "--speed",
        metavar="X",
        type=_number("a speed", 1e-6),
        help="sim seconds per wall second (default 1)",
    )
    add(
        "--seed",
        metavar="S",
        type=_number("a seed", 0, integer=True),
        help="seed of the random faults (default 0)",
    )
    add(
        "--delay-scale",
        metavar="C",
        type=_number("a scale", 0),
        help="multiply every delay by C (default 1)",
    )
    add(
        "--duration",
        metavar="S",
        type=_number("a duration", 0),
        help="stop after S sim seconds (default: run until SIGINT/SIGTERM)",
    )
    add(
        "--stats-interval",
        metavar="S",
        type=_number("an interval", 0),
        help="log totals every S sim seconds",
    )
    add("--json", metavar="FILE", help="write the final statistics as JSON")
    add("--check", action="store_true", help="validate, print the effective configuration and exit")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _mutable(value: object) -> Any:
    if isinstance(value, dict):
        return {k: _mutable(v) for k, v in value.items()}
    return value


def apply_flags(data: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """The configuration mapping ``data`` with the command-line flags applied."""
    data = _mutable(data)
    for key in ("links", "vehicle_host", "vehicle_port", "gcs_host", "gcs_port", "speed", "seed"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    if args.delay_scale is not None:
        data["delay_scale"] = args.delay_scale
    default = data.setdefault("default", {})
    if not isinstance(default, dict):
        return data  # the schema reports it
    for direction in ("downlink", "uplink"):
        d = default.setdefault(direction, {})
        if not isinstance(d, dict):
            continue
        delay = args.uplink_delay_ms if direction == "uplink" else None
        delay = args.delay_ms if delay is None else delay
        if delay is not None:
            d["delay"] = delay / 1e3
        if args.jitter_ms is not None:
            d["jitter"] = args.jitter_ms / 1e3
        if args.loss is not None:
            d["loss"] = args.loss
    # Outages on every link first, so a link's own outages are added to them.
    for link, start, end in sorted(args.outage, key=lambda o: o[0] is not None):
        for direction in ("downlink", "uplink"):
            base = default.setdefault(direction, {})
            if link is None:
                targets = [base]
                for ov in data.get("overrides", {}).values():
                    d = ov.get(direction) if isinstance(ov, dict) else None
                    if isinstance(d, dict) and "outages" in d:
                        targets.append(d)  # an override's outages replace the default's
            else:
                overrides = data.setdefault("overrides", {})
                target = overrides.setdefault(link, {}).setdefault(direction, {})
                if "outages" not in target:
                    target["outages"] = tuple(base.get("outages", ()))
                targets = [target]
            for target in targets:
                target["outages"] = (*tuple(target.get("outages", ())), (start, end))
    return data


def load_from_args(args: argparse.Namespace):
    """The validated :class:`EmulatorConfig` of the file (if any) and the flags."""
    from protocol.linkemu.config import config_from_mapping, read_document, validate_document

    if args.config:
        doc = read_document(args.config)
        raw = doc.data if doc.data is not None else {}
        if not isinstance(raw, dict):
            return validate_document(doc)  # reports the problem with its line
        return validate_document(doc, apply_flags(raw, args), base_dir=Path(args.config).parent)
    return config_from_mapping(apply_flags({}, args), source="command line")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from protocol.linkemu.emulator import LinkEmulator, run
    from protocol.linkemu.stats import format_stats

    try:
        config = load_from_args(args)
        if args.check:
            print("\n".join(LinkEmulator(config).describe()))
            return 0
        stats = asyncio.run(
            run(config, duration=args.duration, report_interval=args.stats_interval or None)
        )
    except (ConfigError, FormationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # before the signal handlers were installed
        return 130
    print(format_stats(stats))
    if args.json:
        Path(args.json).write_text(json.dumps(stats.as_dict(), indent=2) + "\n")
    return 0
