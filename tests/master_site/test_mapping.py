"""Clutch/indexing, per-DOF scale and rate limit of the master -> follower mapping."""

import pytest

from master_site import mapping
from telecath.core.joints import JointLimits, Joints

DT = 1e-3


def test_engage_indexes_so_the_setpoint_equals_the_follower():
    cfg = mapping.MappingConfig()
    s = mapping.engage(cfg, mapping.initial_state(cfg), Joints(10.0, 5.0, 1.0), Joints(40.0, -3.0, 2.0))
    s, sp, _, _ = mapping.step(cfg, s, Joints(10.0, 5.0, 1.0), Joints.ZERO, True, DT)
    assert sp == Joints(40.0, -3.0, 2.0)


def test_indexing_lets_a_50_mm_rail_command_150_mm_without_jumps():
    cfg = mapping.MappingConfig()
    s = mapping.engage(cfg, mapping.initial_state(cfg), Joints.ZERO, Joints.ZERO)
    setpoints = []
    for _stroke in range(3):
        for h in range(0, 51):  # push the handle along the whole rail with the pedal down
            s, sp, _, _ = mapping.step(cfg, s, Joints(float(h), 0, 0), Joints.ZERO, True, DT)
            setpoints.append(sp.T_mm)
        for h in range(50, -1, -1):  # pedal up: bring the handle back; the follower holds
            s, sp, _, _ = mapping.step(cfg, s, Joints(float(h), 0, 0), Joints.ZERO, False, DT)
            setpoints.append(sp.T_mm)
    assert setpoints[-1] == pytest.approx(150.0)
    assert max(abs(b - a) for a, b in zip(setpoints, setpoints[1:])) <= 1.0 + 1e-9


def test_the_knob_stays_connected_while_the_pedal_is_up():
    cfg = mapping.MappingConfig()
    s = mapping.engage(cfg, mapping.initial_state(cfg), Joints.ZERO, Joints.ZERO)
    s, sp, _, v = mapping.step(cfg, s, Joints(5.0, 5.0, 5.0), Joints(1.0, 1.0, 1.0), False, DT)
    assert sp == Joints(0.0, 0.0, 5.0)
    assert v == Joints(0.0, 0.0, 1.0)  # clutched DOFs exchange no power with the coupling


def test_scale_change_at_run_time_keeps_the_setpoint_continuous():
    cfg = mapping.MappingConfig(scale=Joints(1.0, 1.0, 1.0))
    s = mapping.engage(cfg, mapping.initial_state(cfg), Joints.ZERO, Joints.ZERO)
    s, sp, _, _ = mapping.step(cfg, s, Joints(4.0, 0, 0), Joints.ZERO, True, DT)
    s = mapping.set_scale(s, Joints(4.0, 0, 0), 0, 3.0)
    s, sp2, _, _ = mapping.step(cfg, s, Joints(4.0, 0, 0), Joints.ZERO, True, DT)
    assert sp2.T_mm == sp.T_mm == 4.0
    s, sp3, _, v = mapping.step(cfg, s, Joints(5.0, 0, 0), Joints(2.0, 0, 0), True, DT)
    assert sp3.T_mm == 7.0 and v.T_mm == 6.0
    with pytest.raises(ValueError):
        mapping.set_scale(s, Joints.ZERO, 1, 0.0)


def test_rate_limit_keeps_the_setpoint_within_the_followers_speed():
    cfg = mapping.MappingConfig(max_speed=mapping.FOLLOWER_SPEED)
    s = mapping.engage(cfg, mapping.initial_state(cfg), Joints.ZERO, Joints.ZERO)
    s, sp, rate, _ = mapping.step(cfg, s, Joints(10.0, 0, 0), Joints.ZERO, True, DT)
    assert sp.T_mm == pytest.approx(mapping.FOLLOWER_SPEED.T_mm * DT)
    assert rate.T_mm == pytest.approx(mapping.FOLLOWER_SPEED.T_mm)


def test_a_setpoint_past_the_followers_range_stops_at_its_edge_and_follows_again_on_the_way_back():
    """The follower drops out-of-range setpoints; a run of them starved its watchdog into HOLD every 8 s
    of a soak whose sweep took T a millimetre below 0 after an engage had absorbed the hand's motion."""
    limits = JointLimits()
    cfg = mapping.MappingConfig(limits=limits)
    state = mapping.engage(cfg, mapping.initial_state(cfg), Joints(1.0, 0.0, 0.0), Joints.ZERO)
    setpoints = []
    for h in (0.5, 0.0, -0.5, -1.0, -0.5, 1.0, 1.5):  # the hand goes 2 mm below the follower's T = 0
        state, setpoint, rate, velocity = mapping.step(cfg, state, Joints(h, 0.0, 0.0), Joints(-10.0, 0, 0),
                                                       True, 0.001)
        setpoints.append(setpoint.T_mm)
        assert limits.position_violation(setpoint) is None
    assert setpoints == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5]  # at the edge, then with the hand again, no jump
    _, _, rate, velocity = mapping.step(cfg, state, Joints(-3.0, 0.0, 0.0), Joints(-10.0, 0, 0), True, 0.001)
    assert rate.T_mm == 0.0 and velocity.T_mm == 0.0  # disconnected while past the edge
