"""The authenticated control plane against a real Mosquitto started from docker/'s config.

The broker runs docker/mosquitto.conf with its ACL (docker/mosquitto.acl) and a password
file made here with ``mosquitto_passwd``: the operator may upload, another valid account
may not, only the daemon publishes state, anonymous clients are refused. A real
:class:`FormationService` (not flying: its MQTT bridge is what is under test) takes the
uploads. Also: credentials from a file and the environment, TLS with client certificates,
signed uploads, and fleet names.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import ports
import pytest

from fcbase.errors import ConfigError
from gcs.cli import main
from gcs.mission import load_mission
from gcs.service.mqtt import MqttBridge, MqttSettings, validate_fleet
from gcs.service.service import FormationService, ServiceOptions
from gcs.service.upload import UploadError, upload
from protocol.clock import WallClock

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
MISSION = ROOT / "missions" / "paper-section4.yaml"
ACCOUNTS = ("daemon", "operator", "monitor", "intruder")

pytestmark = pytest.mark.skipif(
    shutil.which("mosquitto") is None or shutil.which("mosquitto_passwd") is None,
    reason="mosquitto and mosquitto_passwd are needed (.ci/run installs them)",
)


def free_tcp_port() -> int:
    return ports.free_port_block(1, tcp=True)  # (tests/ports.py: no race with port 0)


def wait_port(port: int, proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"mosquitto exited: {log.read_text()}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    pytest.fail("mosquitto did not listen")


@contextlib.contextmanager
def mosquitto(tmp: Path, conf: str):
    if os.geteuid() == 0:  # stay root, as the files are in the root-only pytest tmp dir
        conf = "user root\n" + conf
    path = tmp / "mosquitto.conf"
    path.write_text(conf)
    log = tmp / "mosquitto.log"
    with log.open("w") as out:
        proc = subprocess.Popen(["mosquitto", "-c", str(path)], stdout=out, stderr=out)
    try:
        yield proc, log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def accounts(tmp_path) -> dict[str, Path]:
    """A password file for the test's accounts, and one password file per account."""
    passwd = tmp_path / "passwd"
    passwd.touch(mode=0o600)
    files = {}
    for user in ACCOUNTS:
        secret = uuid.uuid4().hex
        subprocess.run(["mosquitto_passwd", "-b", str(passwd), user, secret], check=True)
        f = tmp_path / f"{user}.password"
        f.write_text(secret + "\n")
        f.chmod(0o600)
        files[user] = f
    files["passwd"] = passwd
    return files


@pytest.fixture
def broker(tmp_path, accounts):
    """The shipped configuration on free ports, with the test's password file."""
    port, health = free_tcp_port(), free_tcp_port()
    conf = (DOCKER / "mosquitto.conf").read_text()
    conf = re.sub(r"(?m)^listener\s+1883\b.*$", f"listener {port} 127.0.0.1", conf)
    conf = re.sub(r"(?m)^listener\s+1884\b.*$", f"listener {health} 127.0.0.1", conf)
    conf = conf.replace("/mosquitto/config/mosquitto.passwd", str(accounts["passwd"]))
    conf = conf.replace("/mosquitto/config/mosquitto.acl", str(DOCKER / "mosquitto.acl"))
    conf = conf.replace("/mosquitto/config/health.acl", str(DOCKER / "health.acl"))
    with mosquitto(tmp_path, conf) as (proc, log):
        wait_port(port, proc, log)
        yield port


def settings(port: int, fleet: str, user: str | None, accounts, **kw) -> MqttSettings:
    if user is None:
        return MqttSettings("127.0.0.1", port, fleet, **kw)
    return MqttSettings.from_url(
        f"mqtt://127.0.0.1:{port}",
        fleet,
        username=user,
        password_file=accounts[user],
        **kw,
    )


def service() -> FormationService:
    sc = load_mission(MISSION)
    return FormationService(sc, ServiceOptions(base_port=40000), WallClock())


async def until_connected(bridge: MqttBridge) -> None:
    async with asyncio.timeout(20):
        while not bridge.connected:  # noqa: ASYNC110 - a flag of the bridge, polled briefly
            await asyncio.sleep(0.05)


async def collect(
    s: MqttSettings, topic: str, seconds: float, got: list | None = None
) -> list[tuple[str, bytes]]:
    """Messages on ``topic`` for at most ``seconds``, appended to ``got`` as they come (so a
    caller may stop the collection, by cancelling it, once it has what it waits for)."""
    got = [] if got is None else got
    async with s.client(f"probe-{uuid.uuid4().hex[:8]}") as c:
        await c.subscribe(topic, qos=1)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(seconds):
                async for m in c.messages:
                    got.append((str(m.topic), bytes(m.payload)))
    return got


def test_roles_operator_uploads_daemon_publishes_others_cannot(broker, accounts):
    fleet = f"auth-{uuid.uuid4().hex[:8]}"
    port = broker
    text = MISSION.read_text().replace("name: paper-section4", "name: operator-mission")
    out: dict = {}

    async def scenario():
        svc = service()
        bridge = MqttBridge(settings(port, fleet, "daemon", accounts), svc)
        monitor = settings(port, fleet, "monitor", accounts)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(bridge.run(), name="bridge")
            await until_connected(bridge)
            # collected until the daemon's ack of the operator's upload has come (a fixed
            # window lost it on a loaded machine, where the refusals before took longer)
            seen: list[tuple[str, bytes]] = []
            watch = tg.create_task(collect(monitor, f"formation/{fleet}/#", 120.0, seen))
            await asyncio.sleep(0.5)
            # anonymous and a wrong password are refused at login
            with pytest.raises(UploadError, match=r"(?i)not authori[sz]ed|refused"):
                await upload(b"x", timeout=5, settings=settings(port, fleet, None, accounts))
            bad = MqttSettings("127.0.0.1", port, fleet, username="operator", password="wrong")
            with pytest.raises(UploadError):
                await upload(b"x", timeout=5, settings=bad)
            # a valid account without the operator role: the broker drops its publish
            intruder = settings(port, fleet, "intruder", accounts)
            out["intruder_ack"] = await upload(text.encode(), timeout=3, settings=intruder)
            out["uploads_after_intruder"] = dict(bridge.uploads)
            # nobody but the daemon may publish state
            for who in ("intruder", "operator"):
                async with settings(port, fleet, who, accounts).client(f"fake-{who}") as c:
                    await c.publish(f"formation/{fleet}/state", f'{{"fake": "{who}"}}', qos=1)
            # over the broker's max_packet_size: the broker drops the client, not the daemon
            op = settings(port, fleet, "operator", accounts)
            try:
                out["big"] = await upload(b"#" * 2_000_000, timeout=3, settings=op)
            except UploadError as err:
                out["big"] = err
            out["uploads_after_big"] = dict(bridge.uploads)
            out["operator_ack"] = await upload(
                text.encode(), timeout=10, settings=settings(port, fleet, "operator", accounts)
            )
            async with asyncio.timeout(30):
                while not any(  # noqa: ASYNC110 - the collector's list, polled briefly
                    t.endswith("/mission/ack") and b"operator-mission" in p for t, p in seen
                ):
                    await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)  # anything else still in flight (none expected)
            watch.cancel()
            out["monitor"] = seen
            task.cancel()

    asyncio.run(scenario())
    assert out["intruder_ack"] is None
    assert out["uploads_after_intruder"] == {}
    assert not isinstance(out["big"], dict), out["big"]  # no ack: never relayed
    assert out["uploads_after_big"] == {}
    ack = out["operator_ack"]
    assert ack is not None and ack["accepted"] and ack["mission"] == "operator-mission", ack
    states = [json.loads(p) for t, p in out["monitor"] if t.endswith("/state")]
    assert states and all(s.get("status") == "online" for s in states), states
    assert not any("fake" in s for s in states)
    acks = [json.loads(p) for t, p in out["monitor"] if t.endswith("/mission/ack")]
    assert [a["accepted"] for a in acks] == [True]  # the daemon's ack; no other
    uploads = [t for t, _ in out["monitor"] if t.endswith("/mission/upload")]
    assert len(uploads) == 1  # the operator's; the intruder's never reached anyone


def test_password_from_the_environment_and_never_in_the_repr(accounts, monkeypatch):
    secret = accounts["operator"].read_text().strip()
    s = MqttSettings.from_url(
        "mqtt://127.0.0.1:1", "f", env={"FORMATION_MQTT_PASSWORD": secret,
                                         "FORMATION_MQTT_USERNAME": "operator"}
    )  # fmt: skip
    assert (s.username, s.password) == ("operator", secret)
    assert secret not in repr(s)
    from_file = MqttSettings.from_url("mqtt://u@127.0.0.1:1", "f", password_file=accounts["daemon"])
    assert from_file.password == accounts["daemon"].read_text().strip()
    assert from_file.username == "u"
    with pytest.raises(ConfigError, match="cannot read the MQTT password file"):
        MqttSettings.from_url("mqtt://h", "f", password_file="/nonexistent/pw")
    with pytest.raises(ConfigError, match="needs TLS"):
        MqttSettings.from_url("mqtt://h", "f", cert_file="c.pem", key_file="k.pem")
    with pytest.raises(ConfigError, match="both --mqtt-cert and --mqtt-key"):
        MqttSettings.from_url("mqtts://h", "f", cert_file="c.pem")


def test_signed_uploads_only_an_operator_key_commands_the_fleet(broker, accounts, tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    keys = tmp_path / "keys"
    keys.mkdir()

    def keypair(name: str) -> Path:
        key = Ed25519PrivateKey.generate()
        path = tmp_path / f"{name}.key"
        path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        path.chmod(0o600)
        pub = key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
        return path, pub

    good_key, good_pub = keypair("operator")
    bad_key, _ = keypair("stranger")
    (keys / "operator.pub").write_bytes(good_pub)
    from gcs.service.signed import load_private_key, load_public_keys, sign_upload

    fleet = f"signed-{uuid.uuid4().hex[:8]}"
    port = broker
    text = MISSION.read_bytes()
    out: dict = {}
    op = settings(port, fleet, "operator", accounts)

    async def scenario():
        svc = service()
        daemon = settings(port, fleet, "daemon", accounts, upload_keys=load_public_keys(keys))
        bridge = MqttBridge(daemon, svc)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(bridge.run(), name="bridge")
            await until_connected(bridge)
            out["unsigned"] = await upload(text, timeout=10, settings=op)
            out["stranger"] = await upload(
                sign_upload(text, load_private_key(bad_key)), timeout=10, settings=op
            )
            signed = sign_upload(text, load_private_key(good_key))
            tampered = signed.replace(b"speed: 50", b"speed: 60", 1)
            out["tampered"] = await upload(tampered, timeout=10, settings=op)
            out["signed"] = await upload(signed, timeout=10, settings=op)
            # the CLI signs with --sign-key and reads the password from a file
            out["cli"] = await asyncio.to_thread(
                main,
                ["upload", str(MISSION), "--mqtt", f"mqtt://127.0.0.1:{port}", "--fleet", fleet,
                 "--mqtt-username", "operator", "--mqtt-password-file", str(accounts["operator"]),
                 "--sign-key", str(good_key), "--timeout", "10"],
            )  # fmt: skip
            out["counts"] = dict(bridge.uploads)
            task.cancel()

    asyncio.run(scenario())
    assert out["unsigned"]["reason"] == "unsigned", out["unsigned"]
    assert out["stranger"]["reason"] == "bad_signature"
    assert "not an operator key" in out["stranger"]["errors"][0]
    assert out["tampered"]["reason"] == "bad_signature"
    assert "does not verify" in out["tampered"]["errors"][0]
    assert out["signed"]["accepted"], out["signed"]
    assert out["cli"] == 0
    assert out["counts"] == {"unsigned": 1, "bad_signature": 2, "accepted": 2}
    # a key file others can read is refused
    bad_key.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        load_private_key(bad_key)


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")
def test_tls_with_client_certificates(tmp_path):
    d = tmp_path
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
            "ca.pem", "-days", "1", "-subj", "/CN=test-ca", cwd=d)  # fmt: skip
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for name in ("server", "client"):
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
                f"{name}.csr", "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-out", f"{name}.pem", "-days", "1", "-extfile", "san.ext",
                cwd=d)  # fmt: skip
    port = free_tcp_port()
    conf = (
        f"listener {port} 127.0.0.1\nallow_anonymous true\n"
        f"cafile {d / 'ca.pem'}\ncertfile {d / 'server.pem'}\nkeyfile {d / 'server.key'}\n"
        "require_certificate true\n"
    )
    fleet = f"tls-{uuid.uuid4().hex[:8]}"
    url = f"mqtts://127.0.0.1:{port}"
    with mosquitto(d, conf) as (proc, log):
        wait_port(port, proc, log)
        with_cert = MqttSettings.from_url(
            url,
            fleet,
            ca_file=str(d / "ca.pem"),
            cert_file=str(d / "client.pem"),
            key_file=str(d / "client.key"),
        )
        without = MqttSettings.from_url(url, fleet, ca_file=str(d / "ca.pem"))

        async def probe():
            # connected: no daemon answers, so no ack, but no refusal either
            ok = await upload(b"name: x\n", timeout=2, settings=with_cert)
            with pytest.raises(UploadError):
                await upload(b"name: x\n", timeout=5, settings=without)
            return ok

        assert asyncio.run(probe()) is None
    with pytest.raises(ConfigError, match="TLS setup failed"):
        MqttSettings.from_url(
            url, fleet, cert_file=str(d / "missing.pem"), key_file=str(d / "client.key")
        ).tls_context()


@pytest.mark.parametrize("name", ["+", "#", "a/b", "", "x" * 65, "sp ace"])
def test_bad_fleet_names_are_clear_errors_in_serve_and_upload(name, capsys, tmp_path):
    with pytest.raises(ConfigError):
        validate_fleet(name)
    with pytest.raises(ConfigError):
        MqttSettings("127.0.0.1", 1883, name)
    assert main(["upload", str(MISSION), "--mqtt", "mqtt://127.0.0.1:1", "--fleet", name]) == 2
    err = capsys.readouterr().err
    assert "error: fleet name" in err and "Traceback" not in err
    t0 = time.monotonic()
    code = main(["serve", "--mission", str(MISSION), "--mqtt", "mqtt://127.0.0.1:1",
                 "--fleet", name, "--run-dir", str(tmp_path / "run")])  # fmt: skip
    assert code == 2 and time.monotonic() - t0 < 30
    assert "error: fleet name" in capsys.readouterr().err


def test_good_fleet_names_pass():
    for name in ("default", "demo", "fleet-1.a_b", "x" * 64):
        assert validate_fleet(name) == name
