"""The mechanism's sensors (follower_site/load_cell.py): range, resolution, noise, bandwidth."""

import math
import random

import pytest

from follower_site.load_cell import NANO17_FZ, ForceSensors, SensingConfig, SensorAxis, SensorSpec
from telecath.core.joints import Forces


def test_readings_are_quantized_to_the_resolution_and_saturate_at_the_range():
    axis = SensorAxis(NANO17_FZ, random.Random(0))
    for t, value in enumerate([0.5, -3.0, 30.0, -30.0]):
        axis = SensorAxis(NANO17_FZ, random.Random(t))
        r = axis.read(0.0, value)
        assert r / NANO17_FZ.resolution == pytest.approx(round(r / NANO17_FZ.resolution), abs=1e-9)
        assert abs(r) <= NANO17_FZ.range_ + 1e-12
        assert r == pytest.approx(max(-17.0, min(17.0, value)), abs=4 * NANO17_FZ.resolution)


def test_the_low_pass_reaches_63_percent_after_one_time_constant():
    spec = SensorSpec("ideal", range_=10.0, resolution=0.0, noise_rms=0.0, bandwidth_hz=20.0)
    axis = SensorAxis(spec, random.Random(0))
    axis.read(0.0, 0.0)
    tau = 1.0 / (2 * math.pi * 20.0)
    t, value = 0.0, 0.0
    while t < tau - 1e-12:
        t += 1e-4
        value = axis.read(t, 1.0)
    assert value == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_noise_has_the_specified_rms_and_is_reproducible_per_seed():
    spec = SensorSpec("noisy", range_=10.0, resolution=0.0, noise_rms=0.01, bandwidth_hz=500.0)
    axis = SensorAxis(spec, random.Random(3))
    samples = [axis.read(i * 1e-3, 0.0) for i in range(4000)]
    rms = math.sqrt(sum(s * s for s in samples) / len(samples))
    assert rms == pytest.approx(0.01, rel=0.1)
    a = ForceSensors(SensingConfig(seed=5)).sense(0.0, Forces(0.3, 1.0, 2.0))
    b = ForceSensors(SensingConfig(seed=5)).sense(0.0, Forces(0.3, 1.0, 2.0))
    assert a == b


def test_jump_bound_covers_a_quantum_and_the_noise():
    jump = ForceSensors().jump()
    assert jump[0] == pytest.approx(NANO17_FZ.resolution + 6 * NANO17_FZ.noise_rms)
    assert jump[1] > 0 and jump[2] > 0


@pytest.mark.parametrize("field,value", [("range_", 0.0), ("bandwidth_hz", -1.0), ("noise_rms", -0.1)])
def test_invalid_specs_name_the_field(field, value):
    kwargs = dict(name="x", range_=1.0, resolution=0.0, noise_rms=0.0, bandwidth_hz=1.0)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        SensorSpec(**kwargs)
