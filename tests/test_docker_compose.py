"""The container stack of ``docker/`` (issue 5), checked on a machine without a docker engine.

* ``docker/compose.yaml`` is parsed (with Compose's ``${VAR:-default}`` interpolation,
  defaults only) and cross-checked: every service has an image or a build whose
  Dockerfile exists, bind-mounted host paths exist, networks, volumes and dependencies
  are declared, the addressing of fleet → link emulator → service is consistent.
* ``docker/Dockerfile``: its COPY sources exist and survive its ignore file, it copies
  every package ``pip install .`` needs, runs as a non-root user, ``ENTRYPOINT python -m``.
* Every container command is parsed by the real CLI parser of its module (a wrong flag
  fails), the link emulator's configuration by its loader, the mounted mission by
  ``load_mission``, the Mosquitto configuration by a real ``mosquitto`` (when installed).
* Then the stack's own commands run here as subprocesses on loopback, in the compose
  dependency order, each waited for with its own healthcheck: container host names become
  127.0.0.1, container ports free ports, mounts temporary or repository paths, and the
  service flies 5 s (``--duration 5``). The service must exit 0 and write summary.json.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import warnings
from pathlib import Path

import ports
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE_FILE = DOCKER / "compose.yaml"
PYTHON_MODULES = ("gcs", "vehicle_sim", "protocol.linkemu")
MQTT_FLAGS = ("--mqtt", "--fleet", "--mqtt-username", "--mqtt-password-file")
SERVICE_SECONDS = 5.0


# --------------------------------------------------------------------------- parsing
_VAR = re.compile(r"\$\$|\$\{([A-Za-z_]\w*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_]\w*)")


def interpolate(value, env: dict[str, str] | None = None):
    """Compose variable interpolation (``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-d}``,
    ``${VAR-d}``, ``${VAR:?err}``) of every string in ``value``; ``env`` defaults to empty,
    so the file's own defaults are what is checked."""
    env = env or {}
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        val = env.get(name)
        unset = val is None or (op is not None and op.startswith(":") and val == "")
        if op in (":-", "-") and unset:
            return arg
        if op in (":?", "?") and unset:
            raise ValueError(f"${{{name}}} is required: {arg}")
        return val or ""

    return _VAR.sub(sub, value)


def load_compose(profiles: tuple[str, ...] = ()) -> dict:
    """The compose file as ``docker compose [--profile P ...]`` sees it: a service with
    ``profiles`` is in only when one of them is given (the ``agents`` profile is checked
    in tests/test_docker_agents.py)."""
    data = interpolate(yaml.safe_load(COMPOSE_FILE.read_text()))
    data["services"] = {
        k: v
        for k, v in data["services"].items()
        if not v.get("profiles") or set(v["profiles"]) & set(profiles)
    }
    return data


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


def built_images(compose: dict) -> dict[str, dict]:
    """Image tag → the service that builds it."""
    return {s["image"]: s for s in compose["services"].values() if "build" in s and "image" in s}


def python_services(compose: dict) -> dict[str, dict]:
    """The services that run this project's image (command = ``python -m`` arguments)."""
    ours = built_images(compose)
    return {
        name: s for name, s in compose["services"].items() if "build" in s or s.get("image") in ours
    }


def build_of(compose: dict, svc: dict) -> dict:
    build = svc.get("build") or built_images(compose)[svc["image"]]["build"]
    return {"context": build} if isinstance(build, str) else build


def dockerfile_of(compose: dict, svc: dict) -> tuple[Path, Path]:
    build = build_of(compose, svc)
    context = (DOCKER / build.get("context", ".")).resolve()
    return context, context / build.get("dockerfile", "Dockerfile")


def instructions(dockerfile: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined."""
    out, buf = [], ""
    for raw in dockerfile.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def copies(dockerfile: Path) -> list[tuple[list[str], str]]:
    """(sources, destination) of every COPY/ADD from the build context (not ``--from``)."""
    result = []
    for word, rest in instructions(dockerfile):
        if word not in ("COPY", "ADD"):
            continue
        args = json.loads(rest) if rest.startswith("[") else shlex.split(rest)
        flags = [a for a in args if a.startswith("--")]
        if any(f.startswith("--from") for f in flags):
            continue
        paths = [a for a in args if not a.startswith("--")]
        result.append((paths[:-1], paths[-1]))
    return result


def dockerfile_env(dockerfile: Path) -> dict[str, str]:
    env = {}
    for word, rest in instructions(dockerfile):
        if word == "ENV":
            for item in shlex.split(rest):
                key, _, val = item.partition("=")
                env[key] = val
    return env


def ignore_patterns(dockerfile: Path) -> list[tuple[bool, re.Pattern]]:
    """(exclude?, regex) of ``<Dockerfile>.dockerignore``, in order (last match wins)."""
    out = []
    for raw in dockerfile.with_name(dockerfile.name + ".dockerignore").read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        exclude = not line.startswith("!")
        pat = line.lstrip("!").strip().strip("/")
        rx = ""
        i = 0
        while i < len(pat):
            if pat.startswith("**/", i):
                rx, i = rx + "(?:.*/)?", i + 3
            elif pat.startswith("**", i):
                rx, i = rx + ".*", i + 2
            elif pat[i] == "*":
                rx, i = rx + "[^/]*", i + 1
            elif pat[i] == "?":
                rx, i = rx + "[^/]", i + 1
            elif pat[i] == "[":
                j = pat.index("]", i)
                rx, i = rx + pat[i : j + 1], j + 1
            else:
                rx, i = rx + re.escape(pat[i]), i + 1
        out.append((exclude, re.compile(rx + r"\Z")))
    return out


def ignored(rel: str, patterns: list[tuple[bool, re.Pattern]]) -> bool:
    """Docker's rule: a pattern matching a path or any of its parents decides; last wins."""
    parts = rel.split("/")
    candidates = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    excluded = False
    for exclude, rx in patterns:
        if any(rx.match(c) for c in candidates):
            excluded = exclude
    return excluded


def bind_mounts(svc: dict) -> list[tuple[Path, str, bool]]:
    """(host path, container path, read-only) of the service's bind mounts."""
    out = []
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            src, _, rest = v.partition(":")
            if not src.startswith((".", "/", "~")):
                continue  # a named volume
            target, _, mode = rest.partition(":")
            out.append(((DOCKER / src).resolve(), target, "ro" in mode.split(",")))
        elif v.get("type") == "bind":
            out.append(((DOCKER / v["source"]).resolve(), v["target"], bool(v.get("read_only"))))
    return out


def named_mounts(svc: dict) -> list[tuple[str, str]]:
    out = []
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            src, _, rest = v.partition(":")
            if not src.startswith((".", "/", "~")):
                out.append((src, rest.partition(":")[0]))
        elif v.get("type") == "volume":
            out.append((v["source"], v["target"]))
    return out


def depends(svc: dict) -> dict[str, dict]:
    dep = svc.get("depends_on", {})
    if isinstance(dep, list):
        return {d: {"condition": "service_started"} for d in dep}
    return dep


def start_order(compose: dict) -> list[str]:
    order: list[str] = []
    seen: set[str] = set()

    def visit(name: str, stack: tuple[str, ...]) -> None:
        assert name not in stack, f"dependency cycle: {' -> '.join((*stack, name))}"
        if name in seen:
            return
        for dep in depends(compose["services"][name]):
            visit(dep, (*stack, name))
        seen.add(name)
        order.append(name)

    for name in compose["services"]:
        visit(name, ())
    return order


def option(argv: list[str], flag: str) -> str:
    return argv[argv.index(flag) + 1]


def subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[name]
    raise KeyError(name)


def serve_supports_mqtt() -> bool:
    from gcs.cli import build_parser

    return "--mqtt" in subparser(build_parser(), "serve")._option_string_actions


def without_mqtt(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in MQTT_FLAGS:
            skip = True
        elif not a.startswith(tuple(f + "=" for f in MQTT_FLAGS)):
            out.append(a)
    return out


def map_paths(argv: list[str], paths: dict[str, Path]) -> list[str]:
    """Container paths (mount targets, COPY destinations) → host paths."""
    out = []
    for arg in argv:
        mapped = arg
        for target in sorted(paths, key=len, reverse=True):
            if arg == target or arg.startswith(target.rstrip("/") + "/"):
                mapped = str(paths[target]) + arg[len(target) :]
                break
        out.append(mapped)
    return out


def mount_paths(svc: dict) -> dict[str, Path]:
    """Container path → host path of the service's bind mounts."""
    return {target: src for src, target, _ in bind_mounts(svc)}


# ------------------------------------------------------------------------ the compose file
def test_compose_file_is_well_formed(compose):
    assert "version" not in compose, "the Compose Specification has no version key"
    assert set(compose) <= {"name", "services", "networks", "volumes", "configs", "secrets"} | {
        k for k in compose if k.startswith("x-")
    }
    services = compose["services"]
    assert {"mosquitto", "fleet", "linkemu", "service"} <= set(services)
    networks = set(compose.get("networks") or {})
    volumes = set(compose.get("volumes") or {})
    assert networks, "a user-defined network, so that service names resolve"
    for name, svc in services.items():
        nets = svc.get("networks", [])
        assert nets, f"{name}: not on the user-defined network"
        assert set(nets) <= networks, f"{name}: undeclared network"
        for vol, _ in named_mounts(svc):
            assert vol in volumes, f"{name}: volume {vol!r} not declared"
        for dep, spec in depends(svc).items():
            assert dep in services, f"{name}: depends on unknown {dep!r}"
            cond = spec.get("condition", "service_started")
            assert cond in ("service_started", "service_healthy", "service_completed_successfully")
            if cond == "service_healthy":
                assert "healthcheck" in services[dep], f"{name}: {dep} has no healthcheck"
        hc = svc.get("healthcheck")
        if hc is not None:
            assert isinstance(hc["test"], list) and hc["test"][0] in ("CMD", "CMD-SHELL")
    start_order(compose)  # no cycles


def test_every_service_has_an_image_or_a_build_whose_dockerfile_exists(compose):
    ours = built_images(compose)
    assert ours, "the project's image is built by the compose file"
    for name, svc in compose["services"].items():
        assert "image" in svc or "build" in svc, name
        if name in python_services(compose):
            context, dockerfile = dockerfile_of(compose, svc)
            assert context.is_dir(), f"{name}: build context {context}"
            assert dockerfile.is_file(), f"{name}: {dockerfile}"
            assert context == ROOT, "the context is the repository root (pyproject.toml)"
        else:
            ref = svc["image"]
            repo, _, tag = ref.rpartition(":")
            # An external image: pinned to a release line (not pulled here: no engine).
            assert repo and tag and tag != "latest", f"{name}: pin {ref!r}"


def test_bind_mounted_host_paths_exist_and_configs_are_read_only(compose):
    mounted = []
    for name, svc in compose["services"].items():
        for src, target, ro in bind_mounts(svc):
            assert src.exists(), f"{name}: {src} (→ {target}) does not exist"
            assert ro, f"{name}: {target} should be mounted read-only"
            mounted.append(src)
    assert ROOT / "missions" / "paper-section4.yaml" in mounted
    assert DOCKER / "linkemu.yaml" in mounted
    assert DOCKER / "mosquitto.conf" in mounted


def test_the_run_directory_is_on_a_named_volume(compose):
    svc = compose["services"]["service"]
    run_dir = option(svc["command"], "--run-dir")
    assert any(run_dir.startswith(t.rstrip("/") + "/") for _, t in named_mounts(svc)), run_dir


def test_the_programs_share_one_speed():
    raw = yaml.safe_load(COMPOSE_FILE.read_text())["services"]
    speeds = {
        name: option(raw[name]["command"], "--speed") for name in ("fleet", "linkemu", "service")
    }
    assert len(set(speeds.values())) == 1, speeds


# ------------------------------------------------------------------------ the Dockerfile
def _builds(compose) -> set[tuple[Path, Path]]:
    """(context, Dockerfile) of the project's image(s)."""
    return {dockerfile_of(compose, s) for s in python_services(compose).values()}


def _dockerfiles(compose) -> set[Path]:
    return {dockerfile for _, dockerfile in _builds(compose)}


def test_dockerfile_copies_what_exists_and_what_pip_install_needs(compose):
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = {
        p.rstrip("*.") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]
    }
    for context, dockerfile in _builds(compose):
        patterns = ignore_patterns(dockerfile)
        sources = set()
        for srcs, _dest in copies(dockerfile):
            for src in srcs:
                path = context / src
                assert path.exists(), f"COPY {src}: not in the build context"
                assert not ignored(src, patterns), f"COPY {src}: excluded by the ignore file"
                sources.add(src.rstrip("/"))
        needed = {"pyproject.toml", pyproject["project"]["readme"], *packages}
        assert needed <= sources, f"not copied: {sorted(needed - sources)}"


def test_dockerfile_is_a_python_m_image_run_by_a_non_root_user(compose):
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    minor = requires.removeprefix(">=")
    for dockerfile in _dockerfiles(compose):
        ins = instructions(dockerfile)
        froms = [rest.split()[0] for word, rest in ins if word == "FROM"]
        assert froms and all(f == f"python:{minor}-slim" for f in froms), froms
        entry = [rest for word, rest in ins if word == "ENTRYPOINT"]
        assert entry and json.loads(entry[-1]) == ["python", "-m"]
        users = [rest for word, rest in ins if word == "USER"]
        assert users and users[-1].split(":")[0] not in ("root", "0")
        run = " ".join(rest for word, rest in ins if word == "RUN")
        assert "[test]" not in run and "-e " not in run, "no test extra, no editable install"


def test_the_ignore_file_keeps_the_packages_and_drops_the_rest(compose):
    for dockerfile in _dockerfiles(compose):
        patterns = ignore_patterns(dockerfile)
        for pkg in ("fcbase", "gcs", "protocol", "vehicle_sim"):
            for f in (ROOT / pkg).rglob("*"):
                rel = f.relative_to(ROOT).as_posix()
                if f.is_file() and "__pycache__" not in rel:
                    assert not ignored(rel, patterns), rel
        dropped = (
            ".venv/bin/python",
            ".git/HEAD",
            "out/demo/summary.json",
            "tests/test_docker_compose.py",
            "gcs/__pycache__/cli.cpython-311.pyc",
            "missions/paper-section4.yaml",
        )
        for rel in dropped:
            assert ignored(rel, patterns), rel


# ------------------------------------------------------------------ commands and configs
def _static_argv(compose: dict, name: str) -> list[str]:
    svc = compose["services"][name]
    argv = map_paths(svc["command"], mount_paths(svc))
    if argv[0] == "gcs" and not serve_supports_mqtt():
        argv = without_mqtt(argv)
    return argv


@pytest.mark.parametrize("name", ["fleet", "linkemu", "service"])
def test_each_command_is_a_module_whose_parser_accepts_its_flags(compose, name):
    assert name in python_services(compose)
    argv = _static_argv(compose, name)
    module = argv[0]
    assert module in PYTHON_MODULES, module
    assert importlib.util.find_spec(module) is not None
    assert importlib.util.find_spec(f"{module}.__main__") is not None, f"python -m {module}"
    cli = importlib.import_module(f"{module}.cli")
    args = cli.build_parser().parse_args(argv[1:])  # SystemExit(2) on a wrong flag
    if module == "gcs":
        from gcs.mission import load_mission

        assert args.command == "serve"
        load_mission(args.mission)
    elif module == "vehicle_sim":
        cfg = cli.config_from_args(args)  # the mission agrees with --count / --profile
        assert cfg.count == 6
    else:
        assert cli.load_from_args(args).links == 6
        assert cli.main([*argv[1:], "--check"]) == 0


def test_the_service_command_passes_mqtt_flags_the_cli_understands(compose):
    argv = compose["services"]["service"]["command"]
    assert option(argv, "--mqtt") == "mqtt://mosquitto:1883"
    assert option(argv, "--fleet") == "demo"
    if not serve_supports_mqtt():
        pytest.skip("gcs serve has no --mqtt yet: the flags were left out of the parser checks")
    from gcs.cli import build_parser

    build_parser().parse_args(argv[1:])


def test_the_mounted_mission_is_valid_and_is_the_fleet_the_fleet_flies(compose):
    from gcs.mission import load_mission

    fleet = _static_argv(compose, "fleet")
    service = _static_argv(compose, "service")
    assert option(fleet, "--mission") == option(service, "--mission")
    sc = load_mission(option(fleet, "--mission"))
    assert sc.n == int(option(fleet, "--count")) == 6
    assert sc.profile == option(fleet, "--profile") == "fixed-wing"
    if "--duration" in service:  # the default DURATION is the whole mission
        assert float(option(service, "--duration")) == sc.duration


def test_linkemu_config_wires_the_fleet_to_the_service_with_the_demo_delays(compose):
    from gcs.demo import DemoOptions, emulator_config
    from gcs.mission import load_mission
    from protocol.linkemu import config_from_mapping, load_config

    services = compose["services"]
    cfg = load_config(DOCKER / "linkemu.yaml")
    fleet, service = services["fleet"]["command"], services["service"]["command"]
    host, _, port = option(fleet, "--target").rpartition(":")
    assert host == "linkemu" and int(port) == cfg.vehicle_port
    assert cfg.vehicle_host == "0.0.0.0", "the vehicle side listens on the container network"
    assert cfg.gcs_host == "service" and cfg.gcs_port == int(option(service, "--base-port"))
    sc = load_mission(option(_static_argv(compose, "fleet"), "--mission"))
    assert cfg.links == sc.n and cfg.seed == sc.seed
    demo = config_from_mapping(emulator_config(sc, DemoOptions()))
    for k in range(1, sc.n + 1):
        assert cfg.link_faults(k) == demo.link_faults(k), f"link {k}"


def test_udp_bound_healthcheck_script():
    script = DOCKER / "udp_bound.py"
    with contextlib.ExitStack() as stack:
        base = free_port_block(3)
        for k in range(2):
            s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            s.bind(("0.0.0.0", base + k))

        def rc(*args: int) -> int:
            cmd = [sys.executable, str(script), *map(str, args)]
            return subprocess.run(cmd, check=False, capture_output=True, timeout=10).returncode

        assert rc(base, 2) == 0
        assert rc(base) == 0
        assert rc(base, 3) == 1
        assert rc(base + 2) == 1


@pytest.mark.skipif(shutil.which("mosquitto") is None, reason="no mosquitto binary")
def test_mosquitto_conf_starts_a_broker_that_passes_its_healthcheck(compose, tmp_path):
    port = free_port_block(2)
    with broker(tmp_path, port, port + 1) as proc:
        hc = healthcheck_argv(compose, "mosquitto", {1883: port, 1884: port + 1}, {})
        wait_healthy("mosquitto", hc, proc, tmp_path, timeout=10)
        # the control plane refuses anonymous clients; the daemon's shipped account logs in
        anon = subprocess.run(
            ["mosquitto_sub", "-h", "127.0.0.1", "-p", str(port), "-t", "x", "-C", "1", "-W", "2"],
            check=False, capture_output=True, text=True, timeout=10,
        )  # fmt: skip
        assert anon.returncode != 0 and "not authorised" in (anon.stdout + anon.stderr).lower()
        password = (DOCKER / "mqtt" / "daemon.password").read_text().strip()
        daemon = subprocess.run(
            ["mosquitto_pub", "-h", "127.0.0.1", "-p", str(port), "-u", "daemon", "-P", password,
             "-t", "formation/demo/state", "-m", "{}"],
            check=False, capture_output=True, text=True, timeout=10,
        )  # fmt: skip
        assert daemon.returncode == 0, daemon.stderr


# ------------------------------------------------------------------ the stack on loopback
def free_port_block(count: int) -> int:
    """A base port with ``count`` consecutive UDP and TCP ports free on every interface
    (tests/ports.py)."""
    return ports.free_port_block(count, tcp=True)


def localize(argv: list[str], hosts: set[str], ports: dict[int, int], paths: dict[str, Path]):
    """A container argv for this machine: paths mapped, ``HOST:PORT`` of a compose service
    → ``127.0.0.1:port``, and a bare token equal to a mapped container port → its port."""
    host_port = re.compile(rf"\b({'|'.join(map(re.escape, sorted(hosts)))}):(\d+)\b")

    def hp(m: re.Match) -> str:
        port = int(m.group(2))
        return f"127.0.0.1:{ports.get(port, port)}"

    out = []
    for arg in map_paths(argv, paths):
        local = host_port.sub(hp, arg)
        if local.isdigit() and int(local) in ports:
            local = str(ports[int(local)])
        out.append(local)
    return out


def healthcheck_argv(compose: dict, name: str, ports: dict[int, int], paths: dict[str, Path]):
    test = compose["services"][name]["healthcheck"]["test"]
    assert test[0] == "CMD"
    argv = localize(test[1:], set(compose["services"]), ports, paths)
    if argv[0] == "python":
        argv[0] = sys.executable
    return argv


def wait_healthy(name: str, argv: list[str], proc, logs: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        r = subprocess.run(argv, check=False, capture_output=True, text=True, timeout=10)
        if r.returncode == 0:
            return
        if proc.poll() is not None:
            pytest.fail(f"{name} exited ({proc.returncode}) before healthy:\n{tail(logs, name)}")
        if time.monotonic() > deadline:
            pytest.fail(f"{name} not healthy in {timeout} s: {r.stdout}{r.stderr}")
        time.sleep(0.2)


def tail(logs: Path, name: str, lines: int = 25) -> str:
    text = []
    for stream in ("out", "err"):
        f = logs / f"{name}.{stream}"
        if f.exists():
            text.append(
                f"--- {name} std{stream}\n" + "\n".join(f.read_text().splitlines()[-lines:])
            )
    return "\n".join(text)


def mosquitto_mounts(compose: dict) -> dict[str, Path]:
    """Container path → host path of the broker's configuration files."""
    return mount_paths(compose["services"]["mosquitto"])


@contextlib.contextmanager
def broker(tmp: Path, port: int, health_port: int, passwd: Path | None = None):
    """Mosquitto started from docker/mosquitto.conf: the control-plane listener moved to
    ``port``, the healthcheck listener to ``health_port``, the container paths of its
    password and ACL files to the files compose mounts there (``passwd`` replaces the
    shipped password file)."""
    conf = (DOCKER / "mosquitto.conf").read_text()
    conf = re.sub(r"^listener\s+1883\b.*$", f"listener {port} 127.0.0.1", conf, flags=re.M)
    conf = re.sub(r"^listener\s+1884\b.*$", f"listener {health_port} 127.0.0.1", conf, flags=re.M)
    mounts = mosquitto_mounts(yaml.safe_load(COMPOSE_FILE.read_text()))
    if passwd is not None:
        mounts["/mosquitto/config/mosquitto.passwd"] = passwd
    for target, src in mounts.items():
        conf = conf.replace(target, str(src))
    if os.geteuid() == 0:
        # as tests/test_mqtt_auth.py: mosquitto started as root drops to its own user
        # before it reads the password and ACL files, which a checkout in a root-only
        # directory (mktemp -d) then hides from it
        conf = "user root\n" + conf
    path = tmp / "mosquitto.conf"
    path.write_text(conf)
    with (tmp / "mosquitto.out").open("w") as out, (tmp / "mosquitto.err").open("w") as err:
        proc = subprocess.Popen(["mosquitto", "-c", str(path)], stdout=out, stderr=err)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(300)
def test_the_stack_runs_on_loopback(compose, tmp_path):
    services = compose["services"]
    ours = python_services(compose)
    dockerfile = dockerfile_of(compose, services["service"])[1]
    n = 6
    base = free_port_block(2 * n + 2)
    gcs_base = int(option(services["service"]["command"], "--base-port"))
    emu_cfg = yaml.safe_load((DOCKER / "linkemu.yaml").read_text())
    ports = {gcs_base + k: base + k for k in range(n)}
    ports |= {emu_cfg["vehicle_port"] + k: base + n + k for k in range(n)}
    ports[1883] = base + 2 * n
    ports[1884] = base + 2 * n + 1
    hosts = set(services)

    # The link emulator's file, localized like the commands.
    emu_cfg["vehicle_host"] = "127.0.0.1"
    emu_cfg["vehicle_port"] = ports[emu_cfg["vehicle_port"]]
    emu_cfg["gcs_host"] = "127.0.0.1" if emu_cfg["gcs_host"] in hosts else emu_cfg["gcs_host"]
    emu_cfg["gcs_port"] = ports[emu_cfg["gcs_port"]]
    (tmp_path / "linkemu.yaml").write_text(yaml.safe_dump(emu_cfg))

    volumes = {v: tmp_path / "volumes" / v for v in compose.get("volumes") or {}}
    copied = {dest: ROOT / srcs[0] for srcs, dest in copies(dockerfile) if len(srcs) == 1}
    use_mqtt = serve_supports_mqtt() and shutil.which("mosquitto") is not None
    if serve_supports_mqtt() and not use_mqtt:
        warnings.warn("no mosquitto binary: the service runs without --mqtt", stacklevel=1)

    env = {**os.environ, **dockerfile_env(dockerfile), "MPLCONFIGDIR": str(tmp_path / "mpl")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    procs: dict[str, subprocess.Popen] = {}
    with contextlib.ExitStack() as stack:
        for name in start_order(compose):
            svc = services[name]
            paths = dict(copied)
            for src, target, _ in bind_mounts(svc):
                paths[target] = tmp_path / src.name if src == DOCKER / "linkemu.yaml" else src
            for vol, target in named_mounts(svc):
                volumes[vol].mkdir(parents=True, exist_ok=True)
                paths[target] = volumes[vol]
            if name not in ours:
                assert name == "mosquitto"
                if not use_mqtt:
                    continue
                procs[name] = stack.enter_context(broker(tmp_path, ports[1883], ports[1884]))
            else:
                argv = localize(svc["command"], hosts, ports, paths)
                if argv[0] == "gcs":
                    if not use_mqtt:
                        argv = without_mqtt(argv)
                    argv = [a for a in argv if a != "--forever"]
                    # 90 s to connect: at load 5-9 the fleet process took 18 s to start
                    # and 20 s ran out while engaging; a hang is still caught
                    argv += ["--duration", str(SERVICE_SECONDS), "--connect-timeout", "90"]
                work = tmp_path / "work" / name
                work.mkdir(parents=True)
                out = stack.enter_context((tmp_path / f"{name}.out").open("w"))
                err = stack.enter_context((tmp_path / f"{name}.err").open("w"))
                procs[name] = subprocess.Popen(
                    [sys.executable, "-m", *argv], cwd=work, env=env, stdout=out, stderr=err
                )
                stack.callback(_stop, procs[name])
            if "healthcheck" in svc:
                hc = healthcheck_argv(compose, name, ports, paths)
                wait_healthy(name, hc, procs[name], tmp_path, timeout=20)

        svc_proc = procs["service"]
        try:
            # flying is SERVICE_SECONDS; writing the run then builds matplotlib's font cache
            # in a fresh MPLCONFIGDIR (as in the image) and draws the figures: tens of
            # seconds on a loaded machine. A hang is what this bound is for.
            code = svc_proc.wait(timeout=SERVICE_SECONDS + 120)
        except subprocess.TimeoutExpired:
            pytest.fail("the service did not finish\n" + tail(tmp_path, "service"))
        assert code == 0, tail(tmp_path, "service")
        for name in ("fleet", "linkemu"):  # what `docker compose down` does: SIGTERM
            procs[name].send_signal(signal.SIGTERM)
        for name in ("fleet", "linkemu"):
            assert procs[name].wait(timeout=15) == 0, tail(tmp_path, name)

        if use_mqtt:  # the retained state the docs tell mosquitto_sub to watch
            fleet = option(services["service"]["command"], "--fleet")
            r = subprocess.run(
                ["mosquitto_sub", "-h", "127.0.0.1", "-p", str(ports[1883]),
                 "-u", "monitor", "-P", (DOCKER / "mqtt" / "monitor.password").read_text().strip(),
                 "-t", f"formation/{fleet}/state", "-C", "1", "-W", "3"],
                check=False, capture_output=True, text=True, timeout=10,
            )  # fmt: skip
            assert r.returncode == 0 and "status" in json.loads(r.stdout), r.stdout + r.stderr

    run_dir = map_paths(
        [option(services["service"]["command"], "--run-dir")],
        {t: volumes[v] for v, t in named_mounts(services["service"])},
    )[0]
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    assert summary["vehicles"] == n
    assert summary["steps"] > 0
    # the service flew its --duration of mission time (progress.json: once a mission second)
    progress = json.loads((Path(run_dir) / "progress.json").read_text())
    assert progress["mission_time_s"] >= SERVICE_SECONDS - 1.0 - 1e-6, progress
    # the series' time axis is the newest time all six vehicles have telemetry for: the
    # fleet is a wall-clock process of its own, and on a loaded machine it falls behind
    # (3.3 s of 5 seen at load 7, `make test` beside other work), so the series may end
    # early, never late
    assert 0 < summary["sim_time_s"] <= SERVICE_SECONDS + 0.5, summary
    emu_json = map_paths(
        [option(services["linkemu"]["command"], "--json")],
        {t: volumes[v] for v, t in named_mounts(services["linkemu"])},
    )[0]
    assert Path(emu_json).is_file(), "the link emulator writes its statistics on SIGTERM"


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
