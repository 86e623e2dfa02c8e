"""Force sources at the follower: wall, friction, knob load."""

import pytest

from sim.tissue import ContactEnvironment, InsertionFriction, KnobLoad, TissueWall
from telecath.core.joints import Joints


def test_wall_pushes_back_proportionally_and_never_pulls():
    wall = TissueWall(position_mm=20.0, stiffness_n_per_m=1000.0, damping_n_s_per_m=0.0)
    assert wall.force_n(19.0, 5.0) == 0.0
    assert wall.force_n(22.0, 0.0) == pytest.approx(-2.0)
    damped = TissueWall(position_mm=20.0, stiffness_n_per_m=1000.0, damping_n_s_per_m=100.0)
    assert damped.force_n(20.1, -50.0) == 0.0  # leaving fast: the damper would pull, the wall does not
    with pytest.raises(ValueError, match="stiffness"):
        TissueWall(stiffness_n_per_m=0.0)


def test_friction_opposes_motion():
    fr = InsertionFriction()
    t, r = fr.forces(Joints(10.0, 30.0, 0.0))
    assert t < 0 and r < 0
    t, r = fr.forces(Joints(-10.0, -30.0, 0.0))
    assert t > 0 and r > 0
    assert fr.forces(Joints.ZERO) == (0.0, 0.0)


def test_knob_load_resists_bending_and_is_small_in_the_dead_zone():
    knob = KnobLoad()
    if not knob.available:
        pytest.skip("sim.catheter is not installed")
    assert knob.torque_mnm(30.0) < -5.0
    fresh = KnobLoad()
    assert abs(fresh.torque_mnm(3.0)) < 0.2 * abs(KnobLoad().torque_mnm(30.0))
    assert KnobLoad().torque_mnm(-30.0) > 5.0
    assert abs(KnobLoad().torque_mnm(35.0)) < 68.6  # within the master knob motor's stall torque


def test_environment_combines_the_sources():
    env = ContactEnvironment(wall=TissueWall(position_mm=10.0, stiffness_n_per_m=500.0, damping_n_s_per_m=0.0),
                             friction=InsertionFriction(coulomb_n=0.0, viscous_n_s_per_m=0.0,
                                                        rotation_coulomb_mnm=0.0, rotation_viscous_mnm_s_per_rad=0.0),
                             knob=None)
    f = env.forces(Joints(12.0, 0.0, 20.0), Joints.ZERO)
    assert f.T_n == pytest.approx(-1.0) and f.R_mnm == 0.0 and f.B_mnm == 0.0
