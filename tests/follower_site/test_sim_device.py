import pytest

from follower_site.device import FollowerDevice
from follower_site.sim_device import LagFollowerDevice
from telecath.core.joints import JointLimits, Joints


def test_implements_the_protocol():
    assert isinstance(LagFollowerDevice(), FollowerDevice)


def test_first_order_lag_reaches_63_percent_after_tau():
    dev = LagFollowerDevice(tau_s=0.02, limits=JointLimits(max_speed=Joints(1e6, 1e6, 1e6)))
    dev.update(0.0)
    dev.servo_jp(Joints(10.0, 0, 0))
    for k in range(1, 21):
        dev.update(k * 0.001)
    assert dev.measured_js().T_mm == pytest.approx(10 * (1 - 2.718281828 ** -1), rel=1e-3)


def test_speed_limit_and_clamp_and_hold():
    dev = LagFollowerDevice(tau_s=0.001)
    dev.update(0.0)
    dev.servo_jp(Joints(1000.0, 0, 0))  # clamped to the 150 mm rail
    assert dev.setpoint_js().T_mm == 150.0
    dev.update(0.1)
    assert dev.measured_js().T_mm == pytest.approx(30.0 * 0.1)  # 30 mm/s limit
    dev.hold()
    dev.update(0.2)
    assert dev.measured_js().T_mm == pytest.approx(3.0)
    with pytest.raises(ValueError):
        LagFollowerDevice(tau_s=0)
