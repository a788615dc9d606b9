"""MAVLink 2 signing on real UDP: a pymavlink client against the simulated vehicles.

pymavlink's ``MAVLink.signing`` is the third-party implementation: the client signs its
commands with it and verifies everything the vehicle sends with it (``check_signature``
via ``parse_buffer``). Signed commands are obeyed; unsigned, wrongly signed and replayed
ones get no answer, change nothing, and are counted.
"""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as pm
from sitl_helpers import GCS_COMP, GCS_SYS, NAN, RawClient, free_port_block, run_cli, serving

from protocol.clock import WallClock
from protocol.codec import Decoder
from protocol.px4 import Px4Mode
from protocol.signing import SigningKey, Verifier, load_key, timestamp_at
from vehicle_sim.engine import FleetConfig
from vehicle_sim.params import wire_to_value
from vehicle_sim.profiles import MULTICOPTER

KEY = SigningKey.from_passphrase("sitl signing test")
WRONG = SigningKey.from_passphrase("some other signing key")
SPEED = 4.0
ARMED = 128
NO_ACK = 0.5  # wall s: loopback answers take milliseconds
FINAL_TEXT = "RX signing: bad 1 unsigned 1 replay 1"


def pm_signing(mav: Any, key: SigningKey, *, link_id: int, sign: bool = True) -> Any:
    """Signing on a bare pymavlink ``MAVLink``, as mavutil's ``setup_signing`` sets it up."""
    mav.signing.secret_key = key.secret
    mav.signing.sign_outgoing = sign
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp_at(WallClock().unix())
    return mav


class SigningClient(RawClient):
    """The raw pymavlink GCS, signing with ``key`` on link 1 and verifying all it receives
    (an unsigned or badly signed frame from the vehicle lands in ``bad``)."""

    def setup(self, key: SigningKey) -> None:
        pm_signing(self.mav, key, link_id=1)
        self.rx = pm_signing(pm.MAVLink(None, GCS_SYS, GCS_COMP), key, link_id=1, sign=False)
        self.rx.robust_parsing = True

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        if self.peer is None:
            self.peer = (addr[0], addr[1])
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA" or not m.get_signed():
                self.bad += 1
            else:
                self.received.append(m)
        self._changed.set()

    def command_frame(self, mav: Any, command: int, *params: float) -> bytes:
        """A COMMAND_LONG to vehicle 1 packed (and signed, if ``mav`` signs) by ``mav``."""
        p = list(params) + [NAN] * (7 - len(params))
        frame = bytes(pm.MAVLink_command_long_message(1, 1, command, 0, *p).pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return frame

    async def ack(self, frame: bytes, command: int, timeout: float = 2.0) -> int:
        """Send ``frame``; the COMMAND_ACK result for ``command`` (TimeoutError if none)."""
        since = self.mark()
        self.send_raw(frame)
        m = await self.wait_for(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout, since=since
        )
        return int(m.result)

    async def no_ack(self, frame: bytes, command: int) -> bool:
        try:
            await self.ack(frame, command, NO_ACK)
        except TimeoutError:
            return True
        return False

    async def heartbeat(self) -> Any:
        return await self.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0, since=self.mark())

    async def param(self, name: str) -> int:
        since = self.mark()
        self.send(pm.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        m = await self.wait_for(
            lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 2.0, since=since
        )
        return int(wire_to_value(m.param_type, m.param_value))


async def _session() -> dict:
    port = free_port_block(1)
    facts: dict = {}
    cfg = FleetConfig(count=1, profile=MULTICOPTER, signing_key=KEY)
    async with serving(cfg, speed=SPEED, target=("127.0.0.1", port)) as (eng, _):
        c = await SigningClient.open(port)
        c.setup(KEY)
        plain = pm.MAVLink(None, GCS_SYS, GCS_COMP)  # same ids, no signing
        wrong = pm_signing(pm.MAVLink(None, GCS_SYS, GCS_COMP), WRONG, link_id=1)
        try:
            await c.wait_for(lambda m: m.get_type() == "HEARTBEAT")
            posctl = (176, 1, Px4Mode.POSCTL.main, Px4Mode.POSCTL.sub)
            hold = (176, 1, Px4Mode.HOLD.main, Px4Mode.HOLD.sub)
            arm = c.command_frame(c.mav, 400, 1)
            facts["arm"] = await c.ack(arm, 400)
            facts["armed"] = bool((await c.heartbeat()).base_mode & ARMED)
            facts["posctl"] = await c.ack(c.command_frame(c.mav, *posctl), 176)
            facts["mode"] = (await c.heartbeat()).custom_mode
            facts["unsigned_no_ack"] = await c.no_ack(c.command_frame(plain, *hold), 176)
            facts["mode_after_unsigned"] = (await c.heartbeat()).custom_mode
            facts["disarm"] = await c.ack(c.command_frame(c.mav, 400, 0), 400)
            facts["replay_no_ack"] = await c.no_ack(arm, 400)  # the captured ARM, byte for byte
            facts["armed_after_replay"] = bool((await c.heartbeat()).base_mode & ARMED)
            facts["wrong_key_no_ack"] = await c.no_ack(c.command_frame(wrong, 400, 1), 400)
            facts["armed_after_wrong_key"] = bool((await c.heartbeat()).base_mode & ARMED)
            facts["counters"] = {
                name: await c.param(name)
                for name in ("SIM_RX_UNSIGNED", "SIM_RX_REPLAY", "SIM_RX_BAD_SIG", "SIM_RX_BAD_CRC")
            }
            texts = [m.text for m in c.of_type("STATUSTEXT") if m.text.startswith("RX sign")]
            st = await c.wait_for(
                lambda m: m.get_type() == "STATUSTEXT" and m.text == FINAL_TEXT, 5.0
            )
            facts["statustext"] = [*texts, st.text]
            facts["still_obeys"] = await c.ack(c.command_frame(c.mav, 400, 1), 400)
            facts["received"] = len(c.received)
            facts["bad"] = c.bad
            facts["pm_signing"] = (c.rx.signing.goodsig_count, c.rx.signing.badsig_count)
            facts["link_ids"] = {m.get_link_id() for m in c.received}
            facts["decoder"] = eng.decoders[0].counters.as_dict()
        finally:
            c.close()
    return facts


# one worker runs every test of a module-scoped fixture (`--dist loadgroup`, pyproject):
# split over two workers, each would build it
SHARED_FIXTURE = pytest.mark.xdist_group("signing-session")


@pytest.fixture(scope="module")
def session():
    return asyncio.run(_session())


@SHARED_FIXTURE
def test_signed_commands_are_obeyed(session):
    assert session["arm"] == pm.MAV_RESULT_ACCEPTED and session["armed"]
    assert session["posctl"] == pm.MAV_RESULT_ACCEPTED
    assert session["mode"] == Px4Mode.POSCTL.custom_mode
    assert session["disarm"] == pm.MAV_RESULT_ACCEPTED
    assert session["still_obeys"] == pm.MAV_RESULT_ACCEPTED


@SHARED_FIXTURE
def test_unsigned_commands_are_ignored_and_counted(session):
    assert session["unsigned_no_ack"]
    assert session["mode_after_unsigned"] == Px4Mode.POSCTL.custom_mode  # not HOLD
    assert session["counters"]["SIM_RX_UNSIGNED"] == 1


@SHARED_FIXTURE
def test_replayed_and_wrongly_signed_commands_are_ignored_and_counted(session):
    assert session["replay_no_ack"] and not session["armed_after_replay"]
    assert session["wrong_key_no_ack"] and not session["armed_after_wrong_key"]
    c = session["counters"]
    assert c["SIM_RX_REPLAY"] == 1 and c["SIM_RX_BAD_SIG"] == 1 and c["SIM_RX_BAD_CRC"] == 0
    # Reported as the counts grow (a log line too), at most every 2 s per vehicle.
    assert session["statustext"][-1] == "RX signing: bad 1 unsigned 1 replay 1"
    assert session["statustext"][0] == "RX signing: bad 0 unsigned 1 replay 0"
    d = session["decoder"]
    assert (d["unsigned_rejected"], d["replayed"], d["bad_signature"]) == (1, 1, 1)


@SHARED_FIXTURE
def test_everything_the_vehicle_sends_verifies_with_pymavlink(session):
    assert session["bad"] == 0
    good, bad = session["pm_signing"]
    assert good == session["received"] > 20 and bad == 0
    assert session["link_ids"] == {0}


# ----------------------------------------------------------------------------- the CLI


async def _cli(key_file: str, *extra: str) -> tuple[int, str, list[bytes]]:
    port = free_port_block(1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    got: list[bytes] = []
    try:
        code, err = await run_cli(
            "--count", "1", "--target", f"127.0.0.1:{port}", "--signing-key", key_file,
            "--duration", "1", "--speed", "4", *extra,
        )  # fmt: skip
        while True:
            try:
                got.append(s.recv(65536))
            except BlockingIOError:
                break
    finally:
        s.close()
    return code, err, got


def test_cli_signing_key_file_signs_every_frame(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text("cli signing passphrase\n")
    key_file.chmod(0o600)
    code, err, datagrams = asyncio.run(_cli(str(key_file), "--signing-link-id", "7"))
    assert code == 0, err
    assert "signing on" in err and load_key(key_file).fingerprint in err
    assert "cli signing passphrase" not in err
    assert datagrams
    rx = pm_signing(pm.MAVLink(None, 1, 1), load_key(key_file), link_id=0, sign=False)
    rx.robust_parsing = True
    msgs = [m for d in datagrams for m in rx.parse_buffer(d) or []]
    assert msgs and all(m.get_type() != "BAD_DATA" and m.get_signed() for m in msgs)
    assert {m.get_link_id() for m in msgs} == {7}
    dec = Decoder(signing=Verifier(load_key(key_file)))
    assert sum(len(dec.decode(d)) for d in datagrams) == len(msgs)


def test_cli_refuses_an_unreadable_key_file(tmp_path):
    missing = tmp_path / "nope.key"
    code, err, _ = asyncio.run(_cli(str(missing)))
    assert code == 2 and str(missing) in err and "signing key" in err


def test_cli_persists_its_signing_state_beside_the_key(tmp_path):
    import json
    import stat

    key_file = tmp_path / "signing.key"
    key_file.write_text("cli signing passphrase\n")
    key_file.chmod(0o600)
    state = tmp_path / "signing.key.sitl-state.json"
    stamps = []
    for _ in range(2):  # a restart
        code, err, datagrams = asyncio.run(_cli(str(key_file)))
        assert code == 0, err
        rx = pm_signing(pm.MAVLink(None, 1, 1), load_key(key_file), link_id=0, sign=False)
        rx.robust_parsing = True
        msgs = [m for d in datagrams for m in rx.parse_buffer(d) or []]
        assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs)
        stamps.append([int.from_bytes(bytes(m.get_msgbuf())[-12:-6], "little") for m in msgs])
        assert stat.S_IMODE(state.stat().st_mode) == 0o600
        assert json.loads(state.read_text())["timestamp"] >= max(stamps[-1])
    assert min(stamps[1]) > max(stamps[0])  # after the restart, newer than all before


def test_cli_refuses_a_key_file_others_can_read(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text("cli signing passphrase\n")
    key_file.chmod(0o644)
    code, err, _ = asyncio.run(_cli(str(key_file)))
    assert code == 2 and f"chmod 600 {key_file}" in err
