"""The simulated EM tracker: rate, latency, noise, dropouts, outages, seeding, setting errors."""

import numpy as np
import pytest

from sim.tracker import SimulatedTracker, TrackerConfig, TrackerConfigError


def _run(config: TrackerConfig, seconds: float = 2.0, tick_s: float = 0.002, position=(1.0, 2.0, 3.0)):
    tracker = SimulatedTracker(config, "s")
    out = []
    for k in range(int(seconds / tick_s) + 1):
        now = k * tick_s
        tracker.observe(now, position)
        out += [(now, s) for s in tracker.poll(now)]
    return tracker, out


def test_rate_latency_and_noise_follow_the_config():
    config = TrackerConfig(rate_hz=40.0, latency_s=0.02, noise_mm=0.5, seed=3)
    tracker, out = _run(config, seconds=10.0)
    samples = [s for _, s in out]
    assert 395 <= len(samples) <= 401  # 40 Hz for 10 s, the last ones still in flight
    measured = np.array([s.t_measured for s in samples])
    assert np.allclose(np.diff(measured), 0.025, atol=1e-9)
    for received, s in out:
        assert s.t_send == pytest.approx(s.t_measured + 0.02)
        assert s.t_send <= received + 1e-9 < s.t_send + 0.002 + 1e-9  # delivered on the first tick after it is due
    p = np.array([s.position_cm for s in samples])
    assert np.allclose(p.mean(axis=0), (1.0, 2.0, 3.0), atol=0.015)
    assert np.all(np.abs(p.std(axis=0) - 0.05) < 0.01)  # 0.5 mm per axis
    assert samples[0].source == "sim:aurora" and samples[0].rms_mm == pytest.approx(0.5 * 3 ** 0.5)


def test_dropouts_and_outages_lose_samples_and_keep_the_seq_gaps():
    config = TrackerConfig(rate_hz=100.0, latency_s=0.0, dropout=0.2, outages=((1.0, 1.5),), seed=1)
    tracker, out = _run(config, seconds=3.0)
    samples = [s for _, s in out]
    assert not any(1.0 <= s.t_measured < 1.5 for s in samples)
    assert 0.12 < tracker.dropped / tracker.seq - 50 / 301 < 0.28
    assert len({s.seq for s in samples}) == len(samples) and tracker.dropped + len(samples) == tracker.seq


def test_the_same_seed_gives_the_same_samples_and_another_does_not():
    a = [s.position_cm for _, s in _run(TrackerConfig(seed=5), 1.0)[1]]
    b = [s.position_cm for _, s in _run(TrackerConfig(seed=5), 1.0)[1]]
    c = [s.position_cm for _, s in _run(TrackerConfig(seed=6), 1.0)[1]]
    assert a == b and a != c


@pytest.mark.parametrize("kwargs, word", [({"rate_hz": 30.0}, "rate_hz"), ({"rate_hz": 300.0}, "rate_hz"),
                                          ({"latency_s": -0.1}, "latency_s"), ({"noise_mm": float("nan")}, "noise_mm"),
                                          ({"dropout": 1.0}, "dropout"), ({"outages": ((2.0, 1.0),)}, "outages")])
def test_bad_settings_are_one_line_errors_naming_the_setting(kwargs, word):
    with pytest.raises(TrackerConfigError, match=word):
        TrackerConfig(**kwargs)
