"""The telemetry columns and their JSON text (gcs.service.telemetry_json) against the
Python path they replace: Python's ``round``, ``math.atan2``/``math.hypot`` and
``json.dumps``, value for value and bit for bit, over random values with the halfway
cases that numpy's rounding gets wrong put in on purpose."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.service.telemetry_json import (
    SLACK_ULPS,
    TelemetryColumns,
    json_lists,
    round_like_python,
    telemetry_columns,
)

pytestmark = pytest.mark.timeout(120)


def _writers():
    """numpy's writer (None) and, where numba imports, its compiled twin."""
    try:
        from gcs.service import textjit
    except ImportError:
        return [None]
    textjit.warm()
    return [None, textjit.fixed_text]


WRITERS = _writers()


def old_telemetry(sysid, sample_time_s, position_m, velocity_mps, link_age_s, t_digits=6):
    """``MqttBridge.telemetry`` before session 16 (a dict per vehicle from Python floats),
    with ``t_s`` rounded to the microsecond as both layouts now carry it: the oracle
    (``t_digits`` None: ``t_s`` unrounded, as it was; benchmarks/bench_mqtt_telemetry.py)."""
    known = np.isfinite(sample_time_s) & np.isfinite(position_m).all(axis=1)
    known &= np.isfinite(velocity_mps).all(axis=1)
    heard = np.flatnonzero(known)
    out = []
    for sid, t, p, vel, age in zip(
        np.asarray(sysid)[heard].tolist(),
        np.asarray(sample_time_s)[heard].tolist(),
        np.asarray(position_m)[heard].tolist(),
        np.asarray(velocity_mps)[heard].tolist(),
        np.asarray(link_age_s)[heard].tolist(),
        strict=True,
    ):
        out.append(
            (
                sid,
                {
                    "t_s": t if t_digits is None else round(t, t_digits),
                    "sysid": sid,
                    "position_m": [round(x, 3) for x in p],
                    "velocity_mps": [round(x, 3) for x in vel],
                    "heading_deg": round(math.degrees(math.atan2(vel[1], vel[0])), 2),
                    "speed_mps": round(math.hypot(vel[0], vel[1]), 3),
                    "link_age_s": round(max(0.0, age), 4),
                },
            )
        )
    return out


def _halfway(rng, n: int, ndigits: int, scale: float) -> np.ndarray:
    """Values at, and a few ulp either side of, the decimal halves of ``ndigits``
    places (``k + 0.5`` units of the last place), where ``rint(x * 10**n)`` can miss."""
    k = np.floor(rng.uniform(-scale, scale, n) * 10**ndigits)
    x = (k + 0.5) / 10**ndigits
    steps = rng.integers(-3, 4, n)
    return x + steps * np.spacing(x)


def _bits(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.int64)


@pytest.mark.parametrize("ndigits", [2, 3, 4, 6])
def test_rounding_is_pythons_bit_for_bit(ndigits):
    rng = np.random.default_rng(ndigits)
    n = 200_000
    x = np.concatenate(
        [
            _halfway(rng, n, ndigits, 1e4),
            _halfway(rng, n, ndigits, 1.0),
            rng.normal(0, 300, n),
            rng.uniform(0, 1e7, n),  # (a monotonic clock after months: t_s)
            rng.uniform(-1e-3, 1e-3, n),
            # exact ties (dyadic halves: 0.0625 to 3 places, ...) and numbers that are
            # too large to have those decimals
            np.arange(-2000, 2000) / 16,
            [0.0, -0.0, 1e-300, -1e-300, 2.0**50, -(2.0**52), 1e17, 1.5e300, -1.7e308],
            [np.inf, -np.inf, np.nan],
        ]
    )
    got = round_like_python(x, ndigits)
    want = np.array([round(v, ndigits) for v in x.tolist()])
    same = (_bits(got) == _bits(want)) | (np.isnan(got) & np.isnan(want))
    assert same.all(), x[~same][:10]
    # the case this guards: numpy's own rounding differs from Python's on these
    with np.errstate(over="ignore", invalid="ignore"):
        plain = np.rint(x * 10.0**ndigits) / 10.0**ndigits
    assert (_bits(plain) != _bits(want)).sum() > 100
    # and (n, 3) as (n,)
    assert (
        _bits(round_like_python(x[:30000].reshape(-1, 3), ndigits).ravel()) == _bits(want[:30000])
    ).all()


def test_numpys_arctan2_and_hypot_stay_within_the_slack_of_maths():
    """round_like_python trusts numpy's heading and speed to within SLACK_ULPS of
    Python's math; they must differ by far less (a quarter of it) or the doubt set
    would be too small to catch every disagreement."""
    rng = np.random.default_rng(5)
    vx = np.concatenate([rng.normal(0, 5, 300_000), rng.normal(0, 1e-3, 50_000)])
    vy = np.concatenate([rng.normal(0, 5, 300_000), rng.normal(0, 1e3, 50_000)])
    h_np = np.degrees(np.arctan2(vy, vx))
    h_py = np.array([math.degrees(math.atan2(y, x)) for x, y in zip(vx, vy, strict=True)])
    s_np = np.hypot(vx, vy)
    s_py = np.array([math.hypot(x, y) for x, y in zip(vx, vy, strict=True)])
    for a, b in ((h_np, h_py), (s_np, s_py)):
        ulps = np.abs(a - b) / np.spacing(np.abs(b))
        assert ulps.max() <= SLACK_ULPS / 4


def _states(rng, n: int):
    """A fleet's columns with every kind of value telemetry meets: halfway positions,
    velocities whose heading or speed sits on a rounding half, vehicles never heard or
    with NaN states, negative and NaN link ages, -0.0."""
    sysid = np.arange(1, n + 1)
    t = rng.uniform(0, 1e5, n)
    t[:50] = _halfway(rng, 50, 6, 1e3)
    t[50:60] = 0.0
    pos = rng.normal(0, 300, (n, 3))
    pos[: n // 3] = _halfway(rng, 3 * (n // 3), 3, 1e3).reshape(-1, 3)
    vel = rng.normal(0, 5, (n, 3))
    vel[n // 3 : n // 2] = _halfway(rng, 3 * (n // 2 - n // 3), 3, 10).reshape(-1, 3)
    # a heading or a speed on a half of its last place
    m = n // 5
    ang = np.radians(_halfway(rng, m, 2, 180))
    sp = _halfway(rng, m, 3, 10)
    vel[n // 2 : n // 2 + m, 0] = np.cos(ang)
    vel[n // 2 : n // 2 + m, 1] = np.sin(ang)
    vel[n // 2 + m : n // 2 + 2 * m, 0] = sp * np.cos(ang)
    vel[n // 2 + m : n // 2 + 2 * m, 1] = sp * np.sin(ang)
    vel[-5:, :2] = [[0.0, 0.0], [-0.0, 0.0], [-0.0, -0.0], [0.0, -0.0], [-1.0, -0.0]]
    pos[-8] = [-0.0, -0.0004, 0.0004]
    age = rng.uniform(-0.5, 2, n)
    age[::17] = -0.0
    age[::23] = _halfway(rng, len(age[::23]), 4, 1)
    t[rng.integers(0, n, 20)] = np.nan  # never heard
    pos[rng.integers(0, n, 20), rng.integers(0, 3, 20)] = np.nan
    vel[rng.integers(0, n, 20), 1] = np.inf
    age[rng.integers(0, n, 20)] = np.nan
    return sysid, t, pos, vel, age


@pytest.mark.parametrize("writer", WRITERS)
@pytest.mark.parametrize("seed", range(6))
def test_columns_carry_the_old_messages_bit_for_bit(seed, writer):
    cols_in = _states(np.random.default_rng(seed), 3000)
    cols = telemetry_columns(*cols_in)
    want = old_telemetry(*cols_in)
    assert 2000 < len(want) < 3000  # some left out, most kept
    got = cols.rows()
    # the JSON text is the same: every double (-0.0 too) and every key in order
    assert json.dumps(got) == json.dumps(want)
    text = cols.fleet_json(writer)
    assert json.loads(text) == cols.fleet()
    fleet = json.loads(text)
    for key in want[0][1]:
        assert json.dumps(fleet[key]) == json.dumps([m[key] for _, m in want]), key
    # the rows of each column are one vehicle's: numpy reads it as arrays
    assert np.asarray(fleet["position_m"]).shape == (len(want), 3)


@pytest.mark.parametrize("writer", WRITERS)
def test_fleet_text_is_the_json_of_its_values(writer):
    rng = np.random.default_rng(9)
    for nd in (0, 1, 2, 3, 4, 6):
        x = round_like_python(
            np.concatenate(
                [
                    rng.normal(0, 300, 3000),
                    rng.normal(0, 1e-3, 300),
                    rng.normal(0, 1e9, 300),
                    [0.0, -0.0, 1.0, -1.0, 1e-4, 12345678.9, 9.99e9, 10.0, 100.5],
                ]
            ),
            nd,
        )
        ints = rng.integers(-(10**6), 10**6, 900)
        cases = (
            (x, nd),
            (x[:2997].reshape(-1, 3), nd),
            (x[:50].reshape(-1, 1), nd),
            (x[:3000].reshape(-1, 2), nd),
            (ints, None),
            (ints.reshape(-1, 3), None),
            (x[:1], nd),
        )
        for arr, d in cases:
            (text,) = json_lists([(arr, d)], writer)
            assert text == json.dumps(arr.tolist(), separators=(",", ":")), (nd, d)
    # out of fixed notation: below 1e-4 (repr "5e-05"), beyond 15 digits: json.dumps's
    # text, still
    for arr, d in (([5e-05, 1.0], 6), ([1e12, 0.5], 4), ([2e16], 0), ([], 3)):
        (text,) = json_lists([(np.asarray(arr), d)], writer)
        assert text == json.dumps(list(arr), separators=(",", ":"))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError):
            json_lists([(np.array([1.0, bad]), 3)], writer)


@pytest.mark.parametrize("writer", WRITERS)
def test_a_value_that_is_not_finite_makes_the_fleet_text_refuse(writer):
    cols = telemetry_columns(
        np.array([1, 2]),
        np.array([1.0, 2.0]),
        np.zeros((2, 3)),
        np.array([[1.5e308, 1.5e308, 0.0], [1.0, 0.0, 0.0]]),  # speed overflows to inf
        np.zeros(2),
    )
    assert isinstance(cols, TelemetryColumns) and len(cols) == 2
    with pytest.raises(ValueError):
        cols.fleet_json(writer)
    with pytest.raises(ValueError):
        json.dumps(cols.rows(), allow_nan=False)  # as the per-vehicle message does


def test_the_documented_example_is_what_the_bridge_writes():
    """docs/mqtt.md's fleet message example, from the states it shows."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "mqtt.md").read_text()
    block = text.split("```json\n", 1)[1].split("```", 1)[0]
    cols = telemetry_columns(
        np.array([1, 2]),
        np.array([12.25, 12.2500031]),
        np.array([[10.5, -3.25, 30.0], [12.0, -3.0, 30.0006]]),
        np.array([[1.2, 0.0, 0.0], [1.2, 0.05, -0.1]]),
        np.array([0.02, 0.02149]),
    )
    assert cols.fleet_json() == "".join(line.strip() for line in block.splitlines())
