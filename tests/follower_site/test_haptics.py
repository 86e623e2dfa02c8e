"""The follower port in interface units, and the simulated follower that feels the wall."""

from dataclasses import replace

import pytest

from follower_site.haptics import ContactFollowerDevice, FollowerHaptics
from sim.tissue import ContactEnvironment, TissueWall
from telecath.core.joints import Forces, Joints
from telecath.core.messages import Mode


def test_servo_response_must_be_a_fraction():
    with pytest.raises(ValueError, match="servo_response"):
        FollowerHaptics("tdpa", servo_response=1.5)
    with pytest.raises(ValueError, match="servo_response"):
        FollowerHaptics("tdpa", servo_response=lambda dt: 0.0)


def test_not_engaged_leaves_the_device_alone_and_engaging_starts_where_the_follower_is():
    h = FollowerHaptics("tdpa", rate_hz=1000.0)
    assert h.step(0.0, Mode.IDLE, None, 0, None, None, Joints(5.0, 0, 0), Forces.ZERO) is None
    out = h.step(0.001, Mode.ENGAGED, "s", 1, None, None, Joints(5.0, 1.0, 2.0), Forces.ZERO)
    assert out.as_tuple() == pytest.approx((5.0, 1.0, 2.0))


def test_the_coupling_integrates_over_the_real_time_between_ticks():
    """A stalled loop: the drift correction moves as far as the elapsed time allows."""
    h = FollowerHaptics("tdpa", rate_hz=1000.0)
    a = h.step(0.000, Mode.ENGAGED, "s", 1, Joints(1.0, 0, 0), None, Joints.ZERO, Forces.ZERO)  # 1 mm behind
    gain = h.coupling.params[0].drift_gain
    h.coupling.states[0] = replace(h.coupling.states[0], peer_e_in=1e-5)  # a budget to spend
    b = h.step(0.005, Mode.ENGAGED, "s", 1, None, None, Joints(a.T_mm, 0, 0), Forces.ZERO)  # 5 ms later
    assert b.T_mm - a.T_mm == pytest.approx(gain * (1.0 - a.T_mm) * 0.005, rel=1e-6)


def test_contact_device_reads_the_wall_at_its_measured_position():
    dev = ContactFollowerDevice(ContactEnvironment(wall=TissueWall(position_mm=1.0, stiffness_n_per_m=1000.0),
                                                   knob=None), tau_s=0.001)
    dev.update(0.0)
    dev.servo_jp(Joints(2.0, 0, 0))
    for k in range(1, 200):
        dev.update(k * 1e-3)
    assert dev.measured_js().T_mm == pytest.approx(2.0, abs=1e-3)
    assert dev.measured_jf().T_n == pytest.approx(-1.0, abs=2e-3)  # 1 mm into 1000 N/m
