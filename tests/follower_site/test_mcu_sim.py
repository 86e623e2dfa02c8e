import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from follower_site.device import FollowerMcu, GripState, HomingPhase
from follower_site.drives import CART_T, DRIVE_KEYS, FEEDER_R, HANDLER_R, HANDLER_T, FollowerDrives
from follower_site.mcu_sim import McuConfig, McuSim
from follower_site.sequencer import Axis, coast

CONFIG = McuConfig()
DT = 1.0 / CONFIG.rate_hz


def homed(initial=(1.0, -3.0, 0.0, 0.5, -2.0), config=CONFIG) -> McuSim:
    mcu = McuSim(config, initial=np.array(initial))
    assert mcu.home()
    return mcu


def test_implements_the_mcu_protocol():
    assert isinstance(McuSim(), FollowerMcu)


FAST_HOMING = McuConfig(homing_speed=(20.0, 90.0, 0.0, 20.0, 90.0))  # same routine, less simulated time


@settings(max_examples=10, deadline=None)
@given(t=st.floats(-1.5, 140.0), r=st.floats(-400.0, 400.0), c=st.floats(-1.0, 100.0), f=st.floats(-400.0, 400.0))
def test_homing_finds_switches_and_sensors_and_zeroes_the_encoders(t, r, c, f):
    check_homed(homed((t, r, 0.0, c, f), FAST_HOMING), FAST_HOMING)


def test_homing_at_the_default_speeds():
    check_homed(homed((3.0, 10.0, 0.0, 2.0, -20.0)), CONFIG)


def check_homed(mcu: McuSim, config: McuConfig) -> None:
    reading, truth = mcu.read(), mcu.truth()
    assert reading.homed and reading.faults == ()
    # each encoder's zero is where its switch/sensor fired, within one tick of homing speed and a count
    speed = np.array(config.homing_speed)
    res = config.drives.array("resolution")
    tol = speed * DT + 2 * res + 1e-9
    pos = np.array(reading.position)
    assert abs(pos[HANDLER_T] - truth.position[HANDLER_T]) <= tol[HANDLER_T]
    assert abs(pos[CART_T] - truth.position[CART_T]) <= tol[CART_T]
    for axis in (HANDLER_R, FEEDER_R):  # rotational zero = the sensor's rising edge (mod 360)
        wrapped = (truth.position[axis] - pos[axis] + 180.0) % 360.0 - 180.0
        assert abs(wrapped) <= tol[axis]
    # at home and loaded: forward gripper holds, cart gripper open
    assert np.all(np.abs(pos) <= 2 * res + 1e-9)
    assert reading.grippers == (GripState.OPEN, GripState.CLOSED)
    assert truth.holding == (False, True)


def test_homing_starting_inside_a_proximity_window_clears_it_first():
    mcu = McuSim(CONFIG, initial=np.array([0.0, 2.0, 0.0, 0.0, 1.0]))  # both rotations see their targets
    assert mcu.proximity() == (True, True)
    assert mcu.home()
    assert abs(mcu.truth().position[HANDLER_R] % 360.0) < 0.1  # the rising edge at 0, not 2 deg


def test_homing_times_out_when_an_axis_cannot_reach_its_switch():
    mcu = McuSim(McuConfig(homing_phase_timeout_s=1.0), initial=np.array([10.0, 0, 0, 0, 0]))
    mcu.stall_drive("handler_T")
    assert not mcu.home(timeout_s=10.0)
    reading = mcu.read()
    assert reading.homing == HomingPhase.FAILED
    assert reading.faults == ("homing_timeout:SEEK_SWITCHES",)


def test_pid_tracks_a_feed_forward_ramp_closely():
    mcu = homed()
    v = np.array([20.0, 30.0, 40.0, 20.0, 30.0])
    res = CONFIG.drives.array("resolution")
    t0 = mcu.t
    worst = np.zeros(5)
    for k in range(1, 1001):
        t = k * DT
        mcu.set_targets(v * t, v)
        mcu.step_to(t0 + t)
        if k > 200:  # after the start transient (a velocity step)
            # the reading comes after this tick's motion: compare with where the ramp is one tick later
            worst = np.maximum(worst, np.abs(np.array(mcu.read().position) - v * (t + DT)))
    assert np.all(worst <= 3 * res), worst / res  # within a few encoder counts


@settings(max_examples=40, deadline=None)
@example(v=26.985669089226363, a=56.76959711834209, stall_s=1.004)  # stopped 0.38 deg short once
@given(v=st.floats(-40.0, 40.0), a=st.floats(-200.0, 200.0), stall_s=st.floats(0.05, 2.0))
def test_a_target_left_moving_by_a_stalled_host_brakes_and_the_drive_settles_on_it(v, a, stall_s):
    """The host stops sending while the rotation target moves: the board brakes the target to rest
    and its drive stands on it; the sequencer's coast (its model of the board) agrees exactly."""
    mcu = homed()
    start = mcu.read().position
    mcu.set_targets(start, [0.0, v, 0.0, 0.0, 0.0], [0.0, a, 0.0, 0.0, 0.0])
    t_set = mcu.t
    mcu.step_to(t_set + stall_s)
    target, v_ff, a_ff = (x[HANDLER_R] for x in mcu._interpolated())
    ext, decel = CONFIG.extrapolation_s, CONFIG.stale_decel[HANDLER_R]
    modelled = coast(Axis(start[HANDLER_R], v, a), mcu.t - t_set, ext, decel)
    assert (modelled.p, modelled.v, modelled.a) == pytest.approx((target, v_ff, a_ff), abs=1e-9)
    if stall_s > ext + (abs(v) + abs(a) * ext) / decel + 0.01:  # long enough to have stopped
        assert v_ff == 0.0 and a_ff == 0.0, (v_ff, a_ff)
        mcu.step_to(mcu.t + 0.3)
        res = CONFIG.drives.array("resolution")[HANDLER_R]
        assert abs(mcu.read().position[HANDLER_R] - target) <= 2 * res, (mcu.read().position[HANDLER_R], target)


def test_velocity_never_leaves_the_safe_range_even_on_a_huge_step():
    mcu = homed()
    safe = CONFIG.drives.array("safe_speed")
    mcu.set_targets([100.0, 500.0, 50.0, 90.0, -500.0])
    t0 = mcu.t
    peak = np.zeros(5)
    for k in range(1, 3000):
        mcu.step_to(t0 + k * DT)
        peak = np.maximum(peak, np.abs(mcu.truth().velocity))
    assert np.all(peak <= safe + 1e-9)
    assert np.all(peak >= 0.95 * safe)  # and it did use the range


def test_limit_switches_and_forced_switches():
    mcu = homed()
    sw = CONFIG.switches
    assert mcu.switches() == (False, False, False, False)
    mcu.x[HANDLER_T] = sw.handler_front_mm + 0.01
    mcu.x[CART_T] = sw.cart_rear_mm - 0.01
    assert mcu.switches() == (False, True, True, False)
    mcu.force_switch("handler_front", False)
    assert mcu.switches()[1] is False
    mcu.force_switch("handler_front", None)
    assert mcu.switches()[1] is True
    with pytest.raises(ValueError):
        mcu.force_switch("nope")


def test_encoder_slip_shows_in_the_reading_not_in_the_truth():
    mcu = homed()
    before = mcu.truth().position[HANDLER_T]
    mcu.slip_encoder("handler_T", 1.0)
    assert mcu.read().position[HANDLER_T] == pytest.approx(before + 1.0, abs=0.01)
    assert mcu.truth().position[HANDLER_T] == before


def test_shaft_truth_follows_the_grip_points():
    mcu = homed()
    t0 = mcu.t
    # forward holds: moving the handler alone compresses (+ insert) the shaft
    mcu.set_targets([0.5, 0, 0, 0, 0])
    mcu.step_to(t0 + 0.5)
    assert mcu.truth().strain_mm == pytest.approx(-0.5, abs=0.01)
    # the cart grips and moves with the handler while the forward gripper opens: no new strain
    mcu.set_grippers(True, False)
    mcu.step_to(t0 + 1.0)
    assert mcu.truth().holding == (True, False)
    mcu.set_targets([2.5, 0, 0, 2.0, 0])
    mcu.step_to(t0 + 1.5)
    assert mcu.truth().strain_mm == pytest.approx(0.0, abs=0.01)
    # rotation: handler turning against the feeder twists the shaft
    mcu.set_targets([2.5, 3.0, 0, 2.0, 1.0])
    mcu.step_to(t0 + 2.0)
    assert mcu.truth().twist_deg == pytest.approx(2.0, abs=0.02)
    assert DRIVE_KEYS[FEEDER_R] == "feeder_R" and FollowerDrives().feeder_R.key == "feeder_R"
