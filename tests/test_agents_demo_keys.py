"""``gcs demo --agents`` flies the authenticated configuration by default: its own keys in
``OUT/keys`` (private ones 0600), every agent started with ``--supervisor-keys``,
``--agent-key`` and a fresh ``--replay-state``, the supervisor given its key and the
agents' public keys; ``--unsigned`` flies without. No flight here: the keys, the command
lines and what the supervisor and the agents make of them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from network_helpers import MISSIONS

from gcs.agent.auth import load_agent_keys
from gcs.agent.demo import AgentsDemoOptions, commands, demo_keys
from gcs.agent.mission_msg import MissionGate, MissionMessage, decode_ack, encode_ack
from gcs.cli import build_parser
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings
from gcs.service.signed import load_private_key, load_public_keys, verify_upload

TEXT = (MISSIONS / "paper-section4.yaml").read_text()


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_the_demo_makes_its_keys_and_every_agent_is_started_with_them(tmp_path):
    sc = load_mission_text(TEXT, "paper.yaml")
    d = tmp_path / "keys"
    # an earlier run's replay state and a vehicle of another mission: not this fleet's
    (d / "agent-keys").mkdir(parents=True)
    (d / "agent-keys" / "9.pub").write_text("old")
    (d / "agent1.replay.json").write_text(json.dumps({"version": 1, "fleets": {}}))
    (d / "supervisor.key").write_text("old")
    (d / "supervisor.key").chmod(0o644)
    keys = demo_keys(d, sc.vehicle_ids)
    assert not (d / "agent1.replay.json").exists()
    assert sorted(p.name for p in (d / "agent-keys").iterdir()) == [
        f"{v}.pub" for v in sorted(sc.vehicle_ids)
    ]
    for private in (keys.supervisor_key, *keys.agent_key.values()):
        assert private.stat().st_mode & 0o077 == 0, private
    sup_key = load_private_key(keys.supervisor_key)  # refuses a key others may read
    agent_keys = load_agent_keys(keys.agent_keys)
    assert set(agent_keys) == set(sc.vehicle_ids)
    # the supervisor's signature verifies against what the agents are given ...
    gate = MissionGate(1, TEXT, supervisor_keys=load_public_keys(keys.supervisor_keys))
    gate.check(MissionMessage(sc.name, TEXT, 1.7e9, 1.7e9).encode(sup_key))
    # ... and each agent's ack against its own public key only
    ack = encode_ack("s1", 3, None, load_private_key(keys.agent_key[3]), 1.7e9)
    verify_upload(ack, agent_keys[3])
    assert decode_ack(ack)["vehicle"] == 3
    assert keys.agent_key[3].read_bytes() != keys.agent_key[4].read_bytes()

    opt = AgentsDemoOptions(MqttSettings.from_url("mqtt://127.0.0.1:1883", "f1"))
    assert opt.signed  # the default
    cmds = commands(Path("m.yaml"), sc, opt, keys)
    parser = build_parser()
    for vid in sc.vehicle_ids:
        cmd = cmds[f"agent{vid}"]
        assert _flag(cmd, "--supervisor-keys") == str(keys.supervisor_keys)
        assert _flag(cmd, "--agent-key") == str(keys.agent_key[vid])
        assert _flag(cmd, "--replay-state") == str(keys.replay_state[vid])
        args = parser.parse_args(cmd[cmd.index("gcs") + 1 :])  # what `gcs agent` takes
        assert args.agent_key == str(keys.agent_key[vid]) and args.vehicle == vid
    # without keys (--unsigned, or signed off): none of it
    plain = commands(Path("m.yaml"), sc, opt)
    assert not any("--agent-key" in c or "--replay-state" in c for c in plain.values())
    assert plain["fleet"][0] == sys.executable


class _FlownError(Exception):
    pass


def test_gcs_demo_agents_is_signed_unless_asked_not_to_be(tmp_path, monkeypatch):
    import pytest

    import gcs.agent.demo
    from gcs.cli import main

    seen = []

    async def fly_agents(sc, text, opt, on_supervisor=None):
        seen.append(opt)
        raise _FlownError

    monkeypatch.setattr(gcs.agent.demo, "fly_agents", fly_agents)
    argv = ["demo", "--agents", "--out", str(tmp_path), "--no-progress"]
    for extra in ([], ["--unsigned"]):
        with pytest.raises(_FlownError):
            main([*argv, *extra])
    assert [o.signed for o in seen] == [True, False]
