"""The master's serial driver against the emulated Mega on a pseudo-terminal."""

from __future__ import annotations

import time

import pytest

from master_site.board_emulator import MasterBoard
from master_site.serial_device import EXPECTED_COUNT_SIZE, MOTOR_TORQUE_LIMIT, device_from_spec
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from tests.serial._support import emulated, event_time, wait_until


class HandHeldHandle:
    """A handle the test moves by hand: position, pedal; it records the force it was given."""

    def __init__(self):
        self.q = Joints.ZERO
        self.pedal = True
        self.force = Forces.ZERO

    def measured_js(self):
        return self.q

    def measured_jv(self):
        return Joints.ZERO

    def pedal_pressed(self):
        return self.pedal

    def servo_jf(self, force):
        self.force = force

    def update(self, now):
        pass

    def close(self):
        pass


def test_reads_the_handle_and_renders_torque(tmp_path):
    hand = HandHeldHandle()
    with emulated(MasterBoard(lambda: hand), tmp_path) as (runtime, path, _):
        device = device_from_spec(f"serial:{path}")
        try:
            hand.q = Joints(10.0, -30.0, 15.0)
            assert wait_until(lambda: abs(device.measured_js().T_mm - 10.0) < EXPECTED_COUNT_SIZE[0], 5.0,
                              lambda: device.update(time.monotonic()))
            q = device.measured_js()
            assert abs(q.R_deg + 30.0) <= EXPECTED_COUNT_SIZE[1] and abs(q.B_deg - 15.0) <= EXPECTED_COUNT_SIZE[2]
            assert device.pedal_pressed()
            device.servo_jf(Forces(5.0, -200.0, 10.0))  # R beyond its motor: clipped at the stall torque
            assert wait_until(lambda: abs(hand.force.T_n - 5.0) < 0.01, 5.0)
            assert hand.force.R_mnm == pytest.approx(-MOTOR_TORQUE_LIMIT[1], rel=1e-3)
            assert hand.force.B_mnm == pytest.approx(10.0, abs=MOTOR_TORQUE_LIMIT[2] / 1e4 + 1e-9)
            assert device.link_status(time.monotonic()).crc_errors == 0
        finally:
            device.close()
        assert wait_until(lambda: hand.force == Forces.ZERO, 5.0)  # closing lets the motors go slack


def test_wrong_board_is_a_one_line_error(tmp_path):
    from follower_site.board_emulator import FollowerBoard

    with emulated(FollowerBoard(), tmp_path) as (_, path, _):
        with pytest.raises(UserError, match="follower board, not a master board"):
            device_from_spec(f"serial:{path}")


def test_unplug_releases_the_pedal_and_a_new_engage_needs_a_fresh_press(tmp_path):
    hand = HandHeldHandle()
    board = MasterBoard(lambda: hand)
    with emulated(board, tmp_path) as (runtime, path, events):
        device = device_from_spec(f"serial:{path}")
        step = lambda: device.update(time.monotonic())  # noqa: E731
        try:
            assert wait_until(device.pedal_pressed, 5.0, step)
            runtime.unplug(0.8)
            assert wait_until(lambda: not device.pedal_pressed(), 5.0, step)
            released = time.monotonic()
            # within the watchdog of the board's unplug (not of the request: the board's thread may be
            # starved first), with room for a loaded machine
            assert released - event_time(events, "unplugged") < 0.1 + 1.0
            assert wait_until(lambda: device.link.connection == 2, 20.0, step)
            assert wait_until(lambda: device.link_status(time.monotonic()).state_age_ms is not None, 5.0, step)
            deadline = time.monotonic() + 0.3
            while time.monotonic() < deadline:  # the pedal is still held down: not a new engage
                step()
                assert not device.pedal_pressed()
            hand.pedal = False
            assert wait_until(lambda: device._pedal is False, 5.0, step)
            hand.pedal = True
            assert wait_until(device.pedal_pressed, 5.0, step)
            assert board.power_cycles == 1
        finally:
            device.close()


class RampingHandle(HandHeldHandle):
    """A handle turned at constant speed by the board's clock (what the board's encoders then count)."""

    SPEED = Joints(15.0, 37.0, 30.0)  # mm/s, deg/s, deg/s: R close to the follower's 40 deg/s limit

    def update(self, now):
        self.q = Joints(*(v * now for v in self.SPEED.as_tuple()))


def test_the_handle_velocity_from_encoder_counts_stays_near_the_true_speed_and_under_the_limit(tmp_path):
    """Each count change over one 1 ms board tick is 86 deg/s on R: differentiated per tick and low-passed
    at 40 Hz, the estimate peaked at 47 deg/s for a 37.7 deg/s sweep, and the follower dropped 10 % of the
    demo's commands as over_speed (their velocity field over its 40 deg/s limit)."""
    from telecath.core.joints import JointLimits

    limit = JointLimits().max_speed
    with emulated(MasterBoard(RampingHandle), tmp_path) as (_, path, _):
        device = device_from_spec(f"serial:{path}")
        try:
            estimates = []
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                device.update(time.monotonic())
                estimates.append(device.measured_jv())
                device.servo_jf(Forces.ZERO)  # as the master's loop does every tick (the handle starts at the first)
                time.sleep(0.001)  # a 1 kHz loop's pace, not a synchronization
        finally:
            device.close()
    settled = estimates[len(estimates) // 3:]  # after the first second
    assert len(settled) > 200
    for axis in ("T_mm", "R_deg", "B_deg"):
        values = [getattr(v, axis) for v in settled]
        true, worst = getattr(RampingHandle.SPEED, axis), max(abs(x - getattr(RampingHandle.SPEED, axis)) for x in values)
        assert worst < 0.15 * true, (axis, true, min(values), max(values))  # the old estimate: -57 % to +66 %
        assert max(abs(x) for x in values) < getattr(limit, axis), axis


def test_the_handle_reads_where_it_is_at_the_hosts_tick_between_counts(tmp_path):
    """The raw count is up to half a count off the handle and, at the host's tick, a state's way up and
    the board tick's age behind it: at 15 mm/s, 37 and 30 deg/s about a third of a count on T and B. The
    encoder line at the board time of the tick reads closer than a tenth of a count, median."""
    with emulated(MasterBoard(RampingHandle), tmp_path) as (runtime, path, _):
        device = device_from_spec(f"serial:{path}")
        try:
            errors = []
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                device.update(time.monotonic())
                truth = RampingHandle.SPEED.scaled(Joints(*(runtime.board_time(),) * 3))  # the board's clock now
                errors.append([abs(m - t) / c for m, t, c in zip(device.measured_js().as_tuple(), truth.as_tuple(),
                                                                 EXPECTED_COUNT_SIZE)])
                device.servo_jf(Forces.ZERO)  # as the master's loop does every tick (the handle starts at the first)
                time.sleep(0.001)  # a 1 kHz loop's pace, not a synchronization
        finally:
            device.close()
    settled = errors[len(errors) // 3:]
    assert len(settled) > 200
    for i, axis in enumerate(("T", "R", "B")):
        median = sorted(e[i] for e in settled)[len(settled) // 2]
        assert median < 0.1, (axis, median)
