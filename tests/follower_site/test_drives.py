import math

import numpy as np
import pytest

from follower_site.drives import (
    CART_MM_PER_REV,
    PAPER_STROKE_MM,
    TABLE_CART_MM_PER_REV,
    Drive,
    FollowerDrives,
    GripperSpec,
    gripper_step,
    n20,
    reference_speed_limits,
    stepper_drive,
)
from follower_site.mechanism_device import MechanismConfig
from telecath.core.joints import JointLimits


def test_shaft_resolutions_match_the_papers_motor_table():
    d = FollowerDrives()
    table = {"handler_T": 0.113, "handler_R": 0.034, "handler_B": 0.013, "cart_T": 0.061, "feeder_R": 0.043}
    for drive in d.as_tuple():
        assert round(drive.motor.shaft_resolution_deg, 3) == pytest.approx(table[drive.key]), drive.key


def test_joint_resolution_includes_the_external_stage():
    d = FollowerDrives()
    assert d.handler_R.resolution == pytest.approx(360 / (28 * 380) * 4 / 21)  # 21:4 chain after the gearbox
    assert d.feeder_R.resolution == pytest.approx(360 / (28 * 298) / 4)
    assert d.handler_T.resolution == pytest.approx(5.0 / 3200)  # 5 mm lead, 1/16 microstepping
    assert d.cart_T.resolution == pytest.approx(math.pi * 0.5 * 22 / (28 * 210))


def test_no_load_speeds_at_the_joints():
    d = FollowerDrives()
    assert d.handler_R.no_load_speed == pytest.approx(57 / 60 * 360 * 4 / 21)  # 65.1 deg/s
    assert d.handler_B.no_load_speed == pytest.approx(22 / 60 * 360)  # 132 deg/s
    assert d.feeder_R.no_load_speed == pytest.approx(73 / 60 * 90)  # 109.5 deg/s
    assert d.cart_T.no_load_speed == pytest.approx(100 / 60 * CART_MM_PER_REV)  # 57.6 mm/s
    table_cart = d.with_cart_mm_per_rev(TABLE_CART_MM_PER_REV).cart_T
    assert table_cart.no_load_speed == pytest.approx(3.1)  # the table's 1.86 mm/rev: far below the handler


def test_stall_loads():
    d = FollowerDrives()
    assert d.cart_T.stall_load == pytest.approx(167 * 2 * math.pi / CART_MM_PER_REV)  # ~30 N on the rack
    assert d.handler_R.stall_load == pytest.approx(353 * 21 / 4)  # torque through the chain, mN·m


def test_quantize_is_vectorized_and_within_half_a_count():
    drive = FollowerDrives().cart_T
    x = np.linspace(-3, 3, 101)
    q = drive.quantize(x)
    assert q.shape == x.shape
    assert np.all(np.abs(q - x) <= drive.resolution / 2 + 1e-12)
    assert float(drive.quantize(drive.resolution * 7.2)) == pytest.approx(7 * drive.resolution)


def test_available_load_falls_linearly_with_speed():
    drive = FollowerDrives().feeder_R
    loads = drive.available_load(np.array([0.0, drive.no_load_speed / 2, drive.no_load_speed, 2 * drive.no_load_speed]))
    assert loads == pytest.approx([drive.stall_load, drive.stall_load / 2, 0.0, 0.0])


def test_default_joint_limits_are_within_what_the_drives_can_follow():
    ref = reference_speed_limits(FollowerDrives())
    for limit, allowed in zip(JointLimits().max_speed.as_tuple(), ref):
        assert limit <= allowed


def test_the_tables_cart_value_forces_slower_translation():
    drives = FollowerDrives().with_cart_mm_per_rev(TABLE_CART_MM_PER_REV)
    with pytest.raises(ValueError, match="max_speed.T_mm"):
        MechanismConfig(drives=drives)
    config = MechanismConfig.consistent(drives=drives)
    assert config.limits.max_speed.T_mm == pytest.approx(0.8 * 0.85 * 3.1)
    assert config.limits.max_speed.R_deg == JointLimits().max_speed.R_deg


def test_gripper_closes_in_its_closing_time_and_a_jammed_one_does_not_move():
    spec = GripperSpec()
    assert spec.closing_time_s == pytest.approx(0.15)
    pos = np.zeros(2)
    for _ in range(149):
        pos = gripper_step(pos, np.array([True, True]), 0.001, spec, np.array([False, True]))
    assert 0.99 < pos[0] < 1.0 and pos[1] == 0.0
    pos = gripper_step(pos, np.array([True, True]), 0.002, spec, np.array([False, True]))
    assert pos[0] == 1.0


def test_parameter_validation():
    with pytest.raises(ValueError, match="tau_s"):
        Drive("x", n20(100, 10, 10), "deg", 360.0, tau_s=0.0)
    with pytest.raises(ValueError, match="safe speed"):
        stepper_drive(lead_mm=5.0, safe_mm_s=80.0)
    with pytest.raises(ValueError, match="contact_fraction"):
        GripperSpec(contact_fraction=1.5)
    assert PAPER_STROKE_MM == pytest.approx(137.8 - 35.0)
