"""The simulated physical master: dynamics, motor limits, encoder quantization, pedal."""

import math

import pytest

from master_site.device import MasterDevice
from master_site.haptic_device import MASTER_AXES, TRANSLATION, AxisParams, HapticMasterDevice, axis_step
from sim.operator import HandImpedance, ImpedanceOperator
from telecath.core.joints import Forces, Joints

NO_HAND = (HandImpedance(0, 0, 0),) * 3


def still(_t):
    return Joints.ZERO, Joints.ZERO


def test_implements_the_protocol():
    assert isinstance(HapticMasterDevice(ImpedanceOperator(still)), MasterDevice)


def test_frictionless_axis_accelerates_as_f_over_m():
    p = AxisParams(inertia=0.5, viscous=0.0, coulomb=0.0, coulomb_smoothing=1.0, force_limit=10.0, count=1e-6)
    q = qd = 0.0
    for _ in range(1000):
        q, qd = axis_step(p, 0.0, q, qd, 1.0, 1e-3)
    assert qd == pytest.approx(2.0, rel=1e-9)
    assert q == pytest.approx(0.5 * 2.0 * 1.0, rel=2e-3)


def test_friction_only_removes_energy():
    q, qd = 0.01, 0.2
    energies = []
    for _ in range(2000):
        q, qd = axis_step(TRANSLATION, 0.0, q, qd, 0.0, 1e-3)
        energies.append(0.5 * TRANSLATION.inertia * qd * qd)
    assert all(b <= a + 1e-15 for a, b in zip(energies, energies[1:]))
    assert abs(qd) < 1e-3


def test_reaction_force_is_clipped_to_the_motor_stall_torque():
    dev = HapticMasterDevice(ImpedanceOperator(still, hand=NO_HAND))
    dev.servo_jf(Forces(1000.0, -1000.0, 1000.0))
    t_lim = MASTER_AXES[0].force_limit
    assert dev.last_force.T_n == pytest.approx(t_lim) and t_lim == pytest.approx(0.153 / 0.006)
    assert dev.last_force.R_mnm == pytest.approx(-127.0)
    assert dev.last_force.B_mnm == pytest.approx(68.6)


def test_positions_are_quantized_to_encoder_counts():
    dev = HapticMasterDevice(ImpedanceOperator(still, hand=NO_HAND), initial=Joints(10.0, 3.0, 1.0))
    q = dev.measured_js()
    for value, unit, axis in zip(q.as_tuple(), (1e-3, math.pi / 180, math.pi / 180), MASTER_AXES):
        counts = value * unit / axis.count
        assert counts == pytest.approx(round(counts), abs=1e-6)
    assert abs(q.T_mm - 10.0) <= TRANSLATION.count * 1e3 / 2 + 1e-12
    assert TRANSLATION.count * 1e3 == pytest.approx(0.0754, abs=1e-4)  # 0.72 deg on a 6 mm pulley


def test_the_hand_pulls_the_handle_to_its_target_and_the_pedal_follows_the_foot():
    def target(_t):
        return Joints(5.0, 0.0, 0.0), Joints.ZERO

    dev = HapticMasterDevice(ImpedanceOperator(target, pedal_up=((0.5, 0.7),)))
    for k in range(3001):
        dev.update(k * 1e-3)
        if k == 600:
            assert not dev.pedal_pressed()
    assert dev.pedal_pressed()
    assert dev.true_js().T_mm == pytest.approx(5.0, abs=0.6)  # Coulomb friction / hand stiffness
    assert abs(dev.measured_jv().T_mm) < 1.0


def test_the_velocity_of_a_steadily_moved_handle_reads_its_speed_between_encoder_counts():
    """One T count (75 µm) every 5 ms at 15 mm/s: differenced per 1 ms tick and low-passed at 40 Hz the
    estimate swung from 7 to 23 mm/s at the counts; the encoder fit (the serial driver's too) stays near
    the handle's true speed (which the hand's grip makes sway a little, most on the light knob)."""
    def ramp(t):
        return Joints(15.0 * t, 37.0 * t, 30.0 * t), Joints(15.0, 37.0, 30.0)

    dev = HapticMasterDevice(ImpedanceOperator(ramp))
    errors = []
    previous = dev.true_js()
    for k in range(1801):  # the knob reaches its 60 deg end stop at 2 s
        dev.update(k * 1e-3)
        true = dev.true_js()
        if k >= 800:  # after the hand has brought the handle up to speed
            speed = ((a - b) / 1e-3 for a, b in zip(true.as_tuple(), previous.as_tuple()))
            errors.append([abs(e - v) for e, v in zip(dev.measured_jv().as_tuple(), speed)])
        previous = true
    for i, (axis, speed) in enumerate((("T_mm", 15.0), ("R_deg", 37.0), ("B_deg", 30.0))):
        worst = max(e[i] for e in errors)
        assert worst < 0.12 * speed, (axis, worst)
