"""The formation service over real UDP on loopback, with delays injected by the link
emulator: the issue's integration tests. Each flies SITL vehicles in the same process
(one sim clock, sped up) through the emulator to the service and back."""

from dataclasses import replace

import numpy as np
import pytest
from network_helpers import near_formation, run, section4

from gcs.offline import simulate
from gcs.scenario import with_overrides

pytestmark = pytest.mark.slow

SPEED = 3.0


def test_paper_delays_corrected_mode_converges():
    sc = with_overrides(near_formation(section4()), duration=60.0)
    res, emu = run(sc, speed=SPEED)
    s = res.summary()
    assert s["formation_error_m"] < 0.05, s
    assert s["velocity_error_mps"] < 0.05, s
    assert s["violations"]["speed"] == 0
    # the telemetry really was delayed by the emulator: median age of tens of ms
    ages = [lk["age_p50_s"] for lk in res.extra["links"]]
    assert min(ages) > 0.01, ages
    assert all(lk["position_samples"] > 1000 for lk in res.extra["links"])
    down = [d for d in emu["directions"] if d["direction"] == "downlink"]
    assert len(down) == 6 and all(d["forwarded"] > 1000 for d in down)
    assert all(d["dropped_loss"] == 0 for d in down)


def test_zero_injected_delay_matches_the_offline_simulator():
    sc = with_overrides(section4(), duration=30.0)
    res, _ = run(sc, speed=2.0, emulate=False)
    takeover = np.array(res.extra["takeover_state"])
    off = simulate(replace(sc, initial_state=takeover))
    keep = res.times >= 0
    e_off = np.interp(res.times[keep], off.times, off.formation_error)
    gap = np.abs(res.formation_error[keep] - e_off)
    assert res.times[keep][-1] > 29.0
    assert gap.max() < 0.5, (gap.max(), res.times[keep][gap.argmax()])


def test_ten_times_the_delays_and_twenty_percent_loss_still_converge():
    sc = with_overrides(near_formation(section4()), duration=60.0)
    res, emu = run(sc, speed=SPEED, delay_scale=10.0, loss=0.2)
    s = res.summary()
    assert s["formation_error_m"] < 0.5, s
    assert s["velocity_error_mps"] < 0.5, s
    loss = [lk["loss_fraction"] for lk in res.extra["links"]]
    assert 0.1 < np.mean(loss) < 0.3, loss
    dropped = sum(d["dropped_loss"] for d in emu["directions"])
    received = sum(d["received"] for d in emu["directions"])
    assert dropped / received == pytest.approx(0.2, abs=0.02)


def test_paper_mode_over_the_network_shows_the_offline_bias():
    sc = with_overrides(near_formation(section4()), duration=60.0, mode="paper")
    res, _ = run(sc, speed=SPEED, emulate=False)
    takeover = np.array(res.extra["takeover_state"])
    off = simulate(replace(sc, initial_state=takeover), "paper")
    net_final, off_final = res.formation_error[-1], off.formation_error[-1]
    assert off_final > 0.5  # the printed protocol's bias
    assert net_final == pytest.approx(off_final, rel=0.2)
    assert res.velocity_error[-1] == pytest.approx(off.velocity_error[-1], rel=0.2)
