"""A mission switch in flight that changes who hears whom, end to end (slow): six simulated
vehicles, six `gcs agent` processes and the supervisor through a private Mosquitto, the
paper's mission started near its arrowhead at Δt = 0.1 s and speed 1; at mission time
~4 s an operator uploads a narrower arrowhead flown over another graph: vehicle 1 hears 3
instead of 2, vehicle 6 hears 4 instead of 5 (its only in-neighbour replaced).

The supervisor signs its switch messages (``--supervisor-key``) and the agents take only
signed ones (``--supervisor-keys``): the signed exchange over the real broker.

What must hold on a loaded machine: the upload is accepted only after every agent
acknowledged (agents 1 and 6 once subscribed to their new in-neighbours); every agent
switched once; agents 1 and 6 fly with states from their new in-neighbours (measured
in-edge delays) and none from the dropped ones; and the formation, measured by the
supervisor against the new shape, converges to it: from the jump at the switch (the
shapes differ by up to 28 m per vehicle) to under a tenth of it after 40 s of the new
mission (offline at the same Δt, from the old shape: 36.6 m → 1.24 m at 30 s → 0.39 m at
40 s)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from agent_helpers import Processes, fleet_name, fly_and_upload, near_formation_text, start_broker
from network_helpers import MISSIONS, free_port_block

from gcs.agent.demo import AgentsDemoOptions
from gcs.agent.mission_msg import body_tag
from gcs.mission import load_mission_text
from gcs.service.mqtt import MqttSettings

DT = 0.1
AFTER = 40.0
"""Mission seconds flown after the switch (the supervisor's and agents' duration count
the mission in force)."""

NARROW = [
    ("2: [-40, 40, 0]", "2: [-30, 30, 0]"),
    ("3: [-80, 80, 0]", "3: [-60, 60, 0]"),
    ("4: [-80, 0, 0]", "4: [-60, 0, 0]"),
    ("5: [-80, -80, 0]", "5: [-60, -60, 0]"),
    ("6: [-40, -40, 0]", "6: [-30, -30, 0]"),
    ("edges: [[2, 1, tau2]", "edges: [[3, 1, tau2]"),  # 1 hears 3, not 2
    ("[5, 6, tau3]]", "[4, 6, tau3]]"),  # 6 hears 4, not 5
    ("name: paper-section4", "name: paper-narrow"),
]


def narrow(text: str) -> str:
    for old, new in NARROW:
        assert old in text, old
        text = text.replace(old, new)
    return text


def _supervisor_key(tmp_path):
    """A supervisor's Ed25519 key file (mode 0600) and a directory with its public key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    key_file = tmp_path / "supervisor.key"
    key_file.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    key_file.chmod(0o600)
    keys = tmp_path / "supervisor-keys"
    keys.mkdir()
    (keys / "supervisor.pub").write_bytes(
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )
    return key_file, keys


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_switch_to_another_graph_is_flown_and_the_formation_converges_to_the_new_shape(
    tmp_path,
):
    text = near_formation_text((MISSIONS / "paper-section4.yaml").read_text(), dt=DT)
    new_text = narrow(text)
    sc, new = load_mission_text(text, "near.yaml"), load_mission_text(new_text, "narrow.yaml")
    base = free_port_block(sc.n + 1)
    port = base + sc.n
    held = []
    acks = []

    key_file, keys = _supervisor_key(tmp_path)
    with Processes(tmp_path) as procs:
        start_broker(port, tmp_path, procs)
        opt = AgentsDemoOptions(
            mqtt=MqttSettings.from_url(f"mqtt://127.0.0.1:{port}", fleet_name()),
            speed=1.0,
            vehicle_port=base,
            duration=AFTER,
            run_dir=tmp_path / "agents",
            connect_timeout=60.0,
            progress=False,
            supervisor_key=key_file,
            supervisor_keys=keys,
        )
        res = asyncio.run(fly_and_upload(sc, text, opt, new_text, 4.0, held, acks))
    sup = held[0]
    switches = res.extra["switches"]
    agents = res.extra["agents"]
    print(f"acks: {acks}\nswitches: {switches}")
    for vid, st in agents.items():
        print(vid, st and (st["mode"], st["edges"], st["switches"], st["rejected"]))
    assert acks and acks[0] is not None and acks[0]["accepted"], acks
    assert len(switches) == 1 and switches[0]["outcome"] == "applied", switches
    sw = switches[0]
    assert sw["in_neighbours"] == {"1": [3, 6], "6": [4]}
    assert sw["acks"] == {str(v): True for v in sc.vehicle_ids}
    for vid, st in agents.items():
        assert st is not None and st["mission_error"] is None, (vid, st)
        assert st["mission_refused"] == {}, (vid, st)  # the signed switch taken
        assert st["mission_tag"] == f"{body_tag(new_text):08x}", (vid, st)
        assert len(st["switches"]) == 1, (vid, st["switches"])
    # the new graph is the one flown: states from the new in-neighbours, none kept from
    # the dropped ones
    for vid, want in (("1", [3, 6]), ("6", [4])):
        edges = {e["from"]: e for e in agents[vid]["edges"]}
        assert sorted(edges) == want, (vid, edges)
        assert all(e["count"] > 0 for e in edges.values()), (vid, edges)
    assert sup.scenario.name == new.name
    # converged to the new shape, measured against it from the switch on
    t, err = res.times, res.formation_error
    assert np.isfinite(err).all() and not res.diverged
    at = sw["apply_at_s"]
    after = err[t >= at]
    peak = float(after[: max(1, int(2.0 / (t[1] - t[0])))].max())
    end = float(np.median(after[-5:]))
    print(f"formation error: {float(err[0]):.2f} m at takeover, {peak:.2f} m after the switch "
          f"at {at:.2f} s, {end:.3f} m at {float(t[-1]):.1f} s")  # fmt: skip
    assert peak > 15.0, "the new shape should be tens of metres from the old one"
    assert end < 0.1 * peak, (peak, end)
