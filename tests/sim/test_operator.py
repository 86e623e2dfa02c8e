"""The impedance hand and the contact script."""

import math

import pytest

from sim.operator import ContactScript, HandImpedance, ImpedanceOperator
from telecath.core.joints import Joints


def test_hand_force_is_spring_and_damper_towards_the_target_in_si():
    hand = (HandImpedance(0.3, 300.0, 6.0), HandImpedance(1e-4, 0.2, 1e-3), HandImpedance(1e-5, 0.05, 1e-4))
    op = ImpedanceOperator(lambda t: (Joints(10.0, 90.0, 0.0), Joints(2.0, 0.0, 0.0)), hand)
    f = op.force(0.0, (0.004, 0.0, 0.0), (0.0, 0.1, 0.0))
    assert f[0] == pytest.approx(300.0 * 0.006 + 6.0 * 0.002)
    assert f[1] == pytest.approx(0.2 * math.pi / 2 - 1e-3 * 0.1)
    assert op.mass == (0.3, 1e-4, 1e-5)
    with pytest.raises(ValueError):
        HandImpedance(-1.0, 1.0, 1.0)


def test_contact_script_stops_in_free_space_then_pushes_through_the_wall():
    s = ContactScript(wall_mm=10.0, standoff_mm=3.0, push_mm=5.0)
    assert s(0.0)[0].T_mm == 0.0
    assert s(s.t_stop)[0].T_mm == pytest.approx(7.0) and s(s.t_stop)[1].T_mm == 0.0
    assert s((s.t_stop + s.t_approach) / 2)[0].T_mm == pytest.approx(7.0)
    assert s(s.t_hold + 1.0)[0].T_mm == pytest.approx(15.0)
    # smooth: velocity is the derivative of position
    t, h = 5.0, 1e-6
    assert s(t)[1].T_mm == pytest.approx((s(t + h)[0].T_mm - s(t - h)[0].T_mm) / (2 * h), rel=1e-4)
