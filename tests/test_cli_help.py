"""The --help a user reads: every option of every command is explained, with examples."""

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest
from network_helpers import free_port_block

from gcs import cli as gcs_cli
from protocol.linkemu import cli as linkemu_cli
from vehicle_sim import cli as vehicle_cli

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "paper-section4.yaml"


def all_parsers():
    """(name, parser) of every command line and every gcs subcommand."""
    found = []

    def walk(name, parser):
        found.append((name, parser))
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(f"{name} {sub_name}", sub)

    walk("python -m gcs", gcs_cli.build_parser())
    walk("python -m vehicle_sim", vehicle_cli.build_parser())
    walk("python -m protocol.linkemu", linkemu_cli.build_parser())
    return found


PARSERS = all_parsers()


def test_every_gcs_command_is_found():
    names = {name.split()[-1] for name, _ in PARSERS}
    assert {"check", "offline", "compare", "serve", "upload", "report", "demo", "agent"} <= names
    assert len(PARSERS) == 11


@pytest.mark.parametrize(("name", "parser"), PARSERS, ids=[n for n, _ in PARSERS])
def test_every_option_has_help(name, parser):
    missing = [
        "/".join(a.option_strings) or a.dest
        for a in parser._actions
        if not (a.help and a.help.strip()) or a.help == argparse.SUPPRESS
    ]
    assert not missing, f"{name}: no help for {missing}"


@pytest.mark.parametrize(("name", "parser"), PARSERS, ids=[n for n, _ in PARSERS])
def test_help_is_written_for_users(name, parser):
    description = (parser.description or "").strip()
    assert description, f"{name}: no description"
    # Not the developers' module docstring, which speaks of the code ("Thin: ...").
    for module in (gcs_cli, vehicle_cli, linkemu_cli):
        assert description != (module.__doc__ or "").strip()
    assert "Thin:" not in description
    epilog = parser.epilog or ""
    assert "example" in epilog and "python -m" in epilog, f"{name}: no examples"
    parser.format_help()  # every %-format in the help strings expands


def test_the_options_the_issue_named_are_explained():
    helps = {}
    for name, parser in PARSERS:
        for action in parser._actions:
            for opt in action.option_strings:
                helps[(name, opt)] = action.help
    for key in [
        ("python -m gcs offline", "--out"),
        ("python -m gcs compare", "--out"),
        ("python -m gcs demo", "--out"),
        ("python -m gcs serve", "--run-dir"),
        ("python -m gcs serve", "--base-port"),
        ("python -m gcs serve", "--fleet"),
        ("python -m gcs upload", "--fleet"),
        ("python -m gcs upload", "--timeout"),
    ]:
        assert len(helps[key]) > 20, key
    assert gcs_cli.RUN_DIR in helps[("python -m gcs serve", "--run-dir")]


def test_serve_prints_its_default_run_directory_at_start(tmp_path):
    """Run where the user is: serve says it writes ./runs/latest before anything else."""
    base = free_port_block(6)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gcs",
            "serve",
            "--mission",
            str(MISSION),
            "--base-port",
            str(base),
            "--connect-timeout",
            "1",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    lines = proc.stdout.splitlines()
    assert lines, proc.stderr
    expected = tmp_path.resolve() / "runs" / "latest"
    assert lines[0] == f"run directory: {expected} (the default; --run-dir DIR to change)"
    assert expected.is_dir()
    # No vehicle answered: a clear error, not a traceback.
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
