"""The metrics message from columns (gcs.service.metrics_json, MqttBridge.metrics_message)
against the per-object path it replaces, kept here as the oracle: the published text
byte for byte ``json.dumps(old_metrics(status), allow_nan=False)``, over hostile fleets
(NaN and infinite link ages, negative ages and delays, -0.0, halfway values, huge
counts, duplicate sysids, edges whose source has no link), with both writers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.service.metrics_json import metrics_message, objects_json
from gcs.service.mqtt import MqttBridge, MqttSettings
from gcs.service.recorder import MetricSample
from gcs.service.status import EdgeDelays, FleetHealth, ServiceStatus

pytestmark = pytest.mark.timeout(120)


def _writers():
    """(numbers' writer, objects' writer): numpy's, and where numba imports the compiled
    numbers alone and the compiled objects (over the compiled numbers where it falls
    back)."""
    try:
        from gcs.service import textjit
    except ImportError:
        return [(None, None)]
    textjit.warm()
    return [(None, None), (textjit.fixed_text, None), (textjit.fixed_text, textjit.objects_text)]


def _wid(w) -> str:
    return {0: "numpy", 1: "compiled", 2: "objects"}[sum(x is not None for x in w)]


WRITERS = _writers()


def old_metrics(st: ServiceStatus) -> dict | None:
    """``MqttBridge.metrics`` before session 16 (an object per link and per edge, from
    Python floats through ``round``), of a status: the oracle."""
    m = st.metrics
    if m is None:
        return None
    vs = st.vehicles
    k = np.flatnonzero(np.isfinite(vs.link_age_s))
    links = [
        {
            "sysid": sysid,
            "age_s": round(max(0.0, age), 4),
            "loss_fraction": round(loss, 4),
            "rejected": rejected,
            "reboots": reboots,
        }
        for sysid, age, loss, rejected, reboots in zip(
            vs.sysid[k].tolist(),
            vs.link_age_s[k].tolist(),
            vs.loss_fraction[k].tolist(),
            vs.rejected[k].tolist(),
            vs.reboots[k].tolist(),
            strict=True,
        )
    ]
    link_age = {lk["sysid"]: lk["age_s"] for lk in links}
    es = st.edges
    edges = [
        {"from": src, "to": dst, "delay_s": round(max(delay, link_age.get(src, 0)), 4)}
        for src, dst, delay in zip(
            es.src.tolist(), es.dst.tolist(), es.delay_s.tolist(), strict=True
        )
    ]
    return {
        "t_s": m.t_s,
        "formation_error_m": m.formation_error_m,
        "velocity_error_mps": m.velocity_error_mps,
        "altitude_error_m": m.altitude_error_m,
        "topology": st.topology,
        "links": links,
        "edges": edges,
        "telemetry_rejected": dict(st.telemetry_rejected),
        "setpoints_guarded": st.setpoints_guarded,
    }


def _halfway(rng, n: int, digits: int, scale: float) -> np.ndarray:
    """Values near and at halfway points of ``digits`` decimals (where numpy's own
    rounding differs from Python's), signed, with a spread of magnitudes."""
    r = rng.integers(0, int(scale * 10**digits), n) + 0.5
    v = r / 10.0**digits + rng.choice([0.0, 1e-13, -1e-13, 1e-17], n)
    return v * rng.choice([1.0, -1.0], n)


def _hostile_status(seed: int, n: int, e: int, *, metrics=True, tame=False) -> ServiceStatus:
    """A status of ``n`` links and ``e`` edges; ``tame``: no value outside fixed
    notation (no 1e300 or 3e-5 age, no count from 10**15)."""
    rng = np.random.default_rng(seed)
    sysid = rng.integers(1, 256, n) if seed % 3 == 0 else np.arange(1, n + 1)
    if seed % 5 == 1 and not tame:
        sysid = rng.integers(-(2**40), 2**62, n)  # (huge, negative, repeated never)
    age = np.concatenate(
        [
            _halfway(rng, n // 2, 4, 100.0),
            rng.exponential(0.3, n - n // 2) * rng.choice([1.0, -1.0], n - n // 2),
        ]
    )
    rng.shuffle(age)
    odd = rng.random(n)
    age[odd < 0.05] = np.nan
    age[(odd >= 0.05) & (odd < 0.08)] = np.inf
    age[(odd >= 0.08) & (odd < 0.1)] = -np.inf
    age[(odd >= 0.1) & (odd < 0.12)] = -0.0
    if not tame:
        age[(odd >= 0.12) & (odd < 0.13)] = 1e300
        age[(odd >= 0.13) & (odd < 0.14)] = 3e-5
    loss = rng.random(n)
    loss[: n // 3] = _halfway(rng, n // 3, 4, 1.0)
    loss[rng.random(n) < 0.05] = -0.0
    loss[rng.random(n) < 0.02] = 0.0
    rejected = rng.integers(0, 10, n)
    reboots = rng.integers(0, 3, n)
    huge = rng.random(n) < (0.0 if tame else 0.02)
    rejected[huge] = rng.integers(10**15, 2**63 - 1, int(huge.sum()))
    # edges: sources among the links (some of NaN age), others no vehicle's
    pool = np.concatenate([sysid, rng.integers(1000, 2000, 8)]) if n else np.arange(5)
    src = rng.choice(pool, e)
    dst = rng.choice(pool, e)
    delay = np.concatenate([_halfway(rng, e // 2, 4, 1.0), rng.normal(0.1, 0.3, e - e // 2)])
    rng.shuffle(delay)
    d_odd = rng.random(e)
    delay[d_odd < 0.05] = -0.0
    delay[(d_odd >= 0.05) & (d_odd < 0.08)] = -1.0
    nan = np.full(n, np.nan)
    vehicles = FleetHealth(
        sysid,
        rng.random(n) < 0.5,
        np.zeros(n),
        np.zeros(n, bool),
        np.column_stack([nan, nan, nan]),
        np.column_stack([nan, nan, nan]),
        age,
        loss,
        rejected,
        reboots,
        [None] * n,
    )
    return ServiceStatus(
        now_s=12.5,
        mission="hostile",
        flying=True,
        mission_time_s=3.25,
        phase_index=0,
        topology="ring" if seed % 2 else None,
        vehicles=vehicles,
        metrics=MetricSample(0.1 * seed + 1 / 3, 0.5, 1e-7, -0.0) if metrics else None,
        edges=EdgeDelays(src, dst, delay),
        telemetry_rejected=(("range", 3), ("time", 2**70)),
        setpoints_guarded=7,
        control_ticks=0,
        skipped_ticks=0,
        stopped_by=None,
    )


def old_state(st: ServiceStatus) -> dict:
    """``MqttBridge.state`` before session 16 (of the whole status): the oracle."""
    return {
        "status": "online",
        "mission": st.mission,
        "phase": "flying" if st.flying else "connecting",
        "phase_index": st.phase_index,
        "topology": st.topology,
        "vehicles": st.vehicles.sysid.tolist(),
        "vehicles_online": st.vehicles_online,
        "mission_time_s": st.mission_time_s,
    }


class _Svc:
    """What the bridge reads of a service, from one status."""

    def __init__(self, st: ServiceStatus) -> None:
        self.st = st
        self.scenario = None

    def link_report(self):
        return self.st.link_report()

    def flight_state(self):
        return self.st.flight_state()


def _bridge(st: ServiceStatus, writer=(None, None)) -> MqttBridge:
    b = MqttBridge(MqttSettings("127.0.0.1", 1883, "metricsjson"), _Svc(st))
    b.text_writer, b.objects_writer = writer
    return b


def _finite_links(st: ServiceStatus) -> ServiceStatus:
    """The status with every non-finite loss made finite (the message is encodable)."""
    vs = st.vehicles
    loss = np.nan_to_num(np.array(vs.loss_fraction), nan=0.25, posinf=0.5, neginf=-0.5)
    return st.__class__(**{**st.__dict__, "vehicles": _with_loss(vs, loss)})


@pytest.mark.parametrize("writer", WRITERS, ids=_wid)
@pytest.mark.parametrize("seed", range(8))
def test_the_text_is_json_dumps_of_the_old_objects_byte_for_byte(seed, writer):
    n, e = [(1000, 3000), (0, 0), (1, 1), (0, 5), (1000, 0), (300, 1000), (2, 7), (999, 999)][seed]
    for tame in (False, True):
        st = _hostile_status(seed, n, e, tame=tame)
        want = json.dumps(old_metrics(st), allow_nan=False)
        msg = _bridge(st).metrics_message()
        assert msg.json(*writer) == want
        assert msg.as_dict() == old_metrics(st)
        assert _bridge(st).metrics() == json.loads(want)


def test_the_compiled_objects_write_a_tame_fleet_and_refuse_what_is_out_of_range():
    """The compiled pass writes the lists itself where every value is in fixed notation
    (else the columns' path would hide it), and gives up (None) on a 1e300 age or a
    count of 10**15, which the columns' path writes instead."""
    textjit = pytest.importorskip("gcs.service.textjit")
    for tame in (True, False):
        msg = _bridge(_hostile_status(0, 1000, 3000, tame=tame)).metrics_message()
        cols = [(msg.sysid, None), (msg.age_s, 4), (msg.loss_fraction, 4)]
        cols += [(msg.rejected, None), (msg.reboots, None)]
        got = textjit.objects_text(("sysid", "age_s", "loss_fraction", "rejected", "reboots"), cols)
        assert (got is None) is not tame
        if tame:
            assert got == json.dumps(msg.as_dict()["links"])


@pytest.mark.parametrize("writer", WRITERS, ids=_wid)
def test_the_awkward_cases_are_in_the_fleets_above(writer):
    """The hostile fleets hold what the test names (else it would pass without them)."""
    st = _hostile_status(0, 1000, 3000)
    doc = old_metrics(st)
    ages = [lk["age_s"] for lk in doc["links"]]
    assert len(doc["links"]) < 1000  # NaN and infinite ages left out
    assert min(ages) == 0.0 and 1e300 in ages
    delays = [ed["delay_s"] for ed in doc["edges"]]
    assert any(type(d) is int for d in delays)  # max(negative, 0) of a source with no link
    assert any(math.copysign(1.0, d) < 0 for d in delays if d == 0)  # -0.0
    assert max(lk["rejected"] for lk in doc["links"]) >= 10**15
    assert len({lk["sysid"] for lk in doc["links"]}) < len(doc["links"])  # repeated sysids
    assert _bridge(st).metrics_message().json(*writer) == json.dumps(doc, allow_nan=False)


@pytest.mark.parametrize("writer", WRITERS, ids=_wid)
@pytest.mark.parametrize("where", ["loss", "delay", "error"])
def test_a_value_that_is_not_finite_raises_as_json_dumps_does(where, writer):
    st = _hostile_status(1, 50, 60)
    st = _finite_links(st)
    if where == "loss":
        loss = np.array(st.vehicles.loss_fraction)
        loss[np.flatnonzero(np.isfinite(st.vehicles.link_age_s))[3]] = np.nan
        st = st.__class__(**{**st.__dict__, "vehicles": _with_loss(st.vehicles, loss)})
    elif where == "delay":
        d = np.array(st.edges.delay_s)
        d[5] = np.inf
        st = st.__class__(**{**st.__dict__, "edges": EdgeDelays(st.edges.src, st.edges.dst, d)})
    else:
        st = st.__class__(**{**st.__dict__, "metrics": MetricSample(1.0, np.nan, 0.0, 0.0)})
    with pytest.raises(ValueError):
        json.dumps(old_metrics(st), allow_nan=False)
    with pytest.raises(ValueError):
        _bridge(st).metrics_message().json(*writer)


def _with_loss(vs: FleetHealth, loss) -> FleetHealth:
    return FleetHealth(
        vs.sysid,
        vs.alive,
        vs.sample_time_s,
        vs.has_state,
        vs.position_m,
        vs.velocity_mps,
        vs.link_age_s,
        loss,
        vs.rejected,
        vs.reboots,
        vs.mode,
    )


@pytest.mark.parametrize("seed", range(4))
def test_the_state_is_the_old_states_text(seed):
    st = _hostile_status(seed, [1000, 0, 1, 37][seed], 3)
    assert json.dumps(_bridge(st).state()) == json.dumps(old_state(st))


def _assert_same(a, b) -> None:
    """Two reports field for field (arrays value for value and of the same dtype kind)."""
    for f in a.__dataclass_fields__:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            assert x.dtype.kind == y.dtype.kind, f
            np.testing.assert_array_equal(x, y, err_msg=f)
        elif isinstance(x, EdgeDelays):
            for c in ("src", "dst", "delay_s"):
                np.testing.assert_array_equal(getattr(x, c), getattr(y, c), err_msg=c)
        else:
            assert x == y, f


def test_the_light_reads_are_the_statuss_fields(tmp_path):
    """``link_report()`` and ``flight_state()`` of the service (links in a hostile
    state) and of the agents' supervisor (before and with a mission) are what their full
    ``status()`` says; the bridge's texts of them the old texts."""
    from test_service_loops import _linked_service
    from test_supervisor_parts import _supervisor

    svc = _linked_service(120, 0)
    sc, clock, sup = _supervisor(tmp_path)
    x0 = np.array(sc.initial_state)
    sup.tracks.add(0, 99.5, x0[0])
    sup.tracks.add(2, 99.75, x0[2] + 0.1)
    clock.set(101.0)
    sup.by_id[sc.vehicle_ids[2]].gate.counts["range"] = 5
    assert svc.status().vehicles.rejected.any() and svc.status().vehicles.reboots.any()
    from test_supervisor_parts import AgentSupervisor, Manual, SupervisorOptions

    waiting = AgentSupervisor(  # no mission yet: no vehicles, no metrics
        None,
        SupervisorOptions(MqttSettings.from_url("mqtt://127.0.0.1", "f2"), run_dir=tmp_path),
        Manual(100.0),
        lambda: 1.7e9,
        text=None,
    )
    assert waiting.link_report().metrics is None and not waiting.flight_state().sysid.size
    for owner in (svc, sup, waiting):
        st = owner.status()
        _assert_same(owner.link_report(), st.link_report())
        _assert_same(owner.flight_state(), st.flight_state())
        b = MqttBridge(MqttSettings("127.0.0.1", 1883, "light"), owner)
        assert json.dumps(b.state()) == json.dumps(old_state(st))
    assert sup.link_report().rejected.tolist() == [0, 0, 5] + [0] * (sc.n - 3)


def test_no_metric_sample_no_message():
    st = _hostile_status(2, 10, 10, metrics=False)
    assert old_metrics(st) is None
    assert _bridge(st).metrics_message() is None
    assert _bridge(st).metrics() is None


def test_an_unencodable_message_is_counted_not_published():
    """The bridge's last line: a NaN in the message is counted in ``unencodable``, as the
    dict's ``json.dumps`` was."""
    import asyncio

    st = _finite_links(_hostile_status(3, 20, 20))
    st = st.__class__(**{**st.__dict__, "metrics": MetricSample(1.0, np.inf, 0.0, 0.0)})
    b = _bridge(st, WRITERS[-1])

    class _Client:
        def __init__(self) -> None:
            self.sent: list[str] = []

        async def publish(self, topic, text, qos=0, retain=False):
            self.sent.append(text)

    client = _Client()
    asyncio.run(b._pub(client, "formation/x/metrics", b.metrics_message()))
    assert b.unencodable == 1 and client.sent == []
    st2 = _finite_links(_hostile_status(3, 20, 20))
    b2 = _bridge(st2, WRITERS[-1])
    asyncio.run(b2._pub(client, "formation/x/metrics", b2.metrics_message()))
    assert client.sent == [json.dumps(old_metrics(st2), allow_nan=False)]


def test_objects_json_is_json_dumps_of_the_objects():
    keys = ("a", "b\u00e9", 'c"')
    vals = [["1", "2"], ["3.5", "-0.0"], ["0", "7"]]
    want = json.dumps([{"a": 1, "b\u00e9": 3.5, 'c"': 0}, {"a": 2, "b\u00e9": -0.0, 'c"': 7}])
    assert objects_json(keys, vals) == want
    assert objects_json(keys, [[], [], []]) == "[]"


def test_metrics_message_of_plain_columns():
    """The function the bridge calls, on its own: a link's negative age clamped to 0.0, an
    edge from it takes its age, an edge from a vehicle never heard its own delay."""
    msg = metrics_message(
        {"t_s": 1.0},
        np.array([4, 5]),
        np.array([-0.5, np.nan]),
        np.array([0.12345, 0.5]),
        np.array([1, 2]),
        np.array([0, 0]),
        np.array([4, 5, 4]),
        np.array([5, 4, 5]),
        np.array([-0.2, -0.2, 0.00015]),
        {"setpoints_guarded": 0},
    )
    assert json.loads(msg.json()) == {
        "t_s": 1.0,
        "links": [{"sysid": 4, "age_s": 0.0, "loss_fraction": 0.1235, "rejected": 1, "reboots": 0}],
        "edges": [
            {"from": 4, "to": 5, "delay_s": 0.0},
            {"from": 5, "to": 4, "delay_s": 0},
            {"from": 4, "to": 5, "delay_s": round(0.00015, 4)},
        ],
        "setpoints_guarded": 0,
    }
