"""The follower's serial driver against the emulated Due on a pseudo-terminal: the shipped
driver, the shipped mechanism device and McuSim behind the wire."""

from __future__ import annotations

import argparse
import math
import time

import pytest

from follower_site.board_emulator import FollowerBoard
from follower_site.mechanism_device import SIM_START, MechanismConfig
from follower_site.serial_device import SerialFollowerMcu, SerialMechanismDevice, device_from_args
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints
from tests.serial._support import emulated, event_time, wait_until
from transport.serial.messages import BoardKind, FollowerState
from transport.serial.port import BoardRefused, PortSpec, SerialLink
from transport.serial.pty_board import LineFaults

CONFIG = MechanismConfig.consistent()


def _board() -> FollowerBoard:
    return FollowerBoard(CONFIG.mcu_config(), initial=SIM_START)


def _device(path: str, timeout: str = "1s") -> SerialMechanismDevice:
    """The device as ``--follower-device serial:PATH,timeout=...`` builds it (homed). A generous
    timeout where staleness is not under test: a loaded 2-core machine stalls processes for 100 ms."""
    args = argparse.Namespace(follower_device=f"serial:{path},timeout={timeout}", stroke_mm=None, cart_mm_per_rev=None)
    return device_from_args(args, JointLimits(), fallback=None)


def _drive_to(device, target: Joints, tolerance: float = 0.3, timeout_s: float = 30.0) -> list[str]:
    """Servo to ``target`` until T and R are within ``tolerance`` (or the deadline); the mechanism
    faults met on the way (each resumed: a starved test process can trip the feeder's checks)."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        now = time.monotonic()
        device.update(now)
        if device.faults():
            seen += device.faults()
            device.resume()
        device.servo_jp(target)
        device.write(now)
        m = device.measured_js()
        if abs(m.T_mm - target.T_mm) < tolerance and abs(m.R_deg - target.R_deg) < tolerance:
            break
        time.sleep(0.001)
    return seen


def _run(device, seconds: float, target=lambda t: Joints.ZERO) -> None:
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < seconds:
        device.update(now)
        device.servo_jp(target(now - t0))
        device.write(now)
        time.sleep(0.001)


def test_homes_and_tracks_through_the_emulated_board(tmp_path):
    with emulated(_board(), tmp_path) as (runtime, path, _):
        device = _device(path)
        try:
            assert device.homed and device.reading.homed
            faults = _drive_to(device, Joints(5.0, 12.0, 0.0))
            measured = device.measured_js()
            assert abs(measured.T_mm - 5.0) < 0.3 and abs(measured.R_deg - 12.0) < 0.3, faults
            assert device.faults() == []
            status = device.link_status(time.monotonic())
            assert status.connected and status.states > 500 and status.crc_errors == 0 and status.resyncs == 0
            assert status.board_errors == {}
        finally:
            device.close()


def test_missing_port_is_a_one_line_error(tmp_path):
    with pytest.raises(UserError, match="no such port") as err:
        _device(str(tmp_path / "ttyACM9"))
    assert "\n" not in str(err.value) and "--follower-device" in str(err.value)


def test_busy_port_is_a_one_line_error(tmp_path):
    with emulated(_board(), tmp_path) as (_, path, _):
        first = SerialLink.open(PortSpec(path, text=f"serial:{path}"), BoardKind.FOLLOWER, "--follower-device",
                                FollowerState)
        try:
            with pytest.raises(UserError, match="busy"):
                _device(path)
        finally:
            first.close()


def test_bad_spec_and_silent_port_are_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="baud must be"):
        PortSpec.parse("serial:/dev/ttyACM0,baud=fast", "--follower-device")
    with pytest.raises(UserError, match="unknown option"):
        PortSpec.parse("serial:/dev/ttyACM0,parity=N", "--follower-device")
    import os
    import tty

    master, slave = os.openpty()  # a terminal nobody answers on
    tty.setraw(slave)
    try:
        with pytest.raises(UserError, match="no answer from the board"):
            SerialLink.open(PortSpec(os.ttyname(slave), text="serial:x"), BoardKind.FOLLOWER, "--follower-device",
                            FollowerState, timeout_s=0.5)
    finally:
        os.close(master)
        os.close(slave)


def test_gains_are_set_and_read_back_and_bad_ones_refused(tmp_path):
    with emulated(_board(), tmp_path) as (runtime, path, _):
        link = SerialLink.open(PortSpec(path, text="serial:x"), BoardKind.FOLLOWER, "--follower-device", FollowerState)
        try:
            mcu = SerialFollowerMcu(link, CONFIG.drives)
            before = mcu.config[1]
            reply = mcu.set_gains(1, kp=before.kp * 0.5, ki=2.0, kd=0.0, safe_speed=before.safe_speed,
                                  max_accel=before.max_accel)
            assert math.isclose(reply.kp, before.kp * 0.5, rel_tol=1e-6) and reply.ki == 2.0
            assert math.isclose(runtime.model.mcu._kp[1], before.kp * 0.5, rel_tol=1e-6)  # the controller runs with it
            with pytest.raises(BoardRefused, match="OUT_OF_RANGE"):
                mcu.set_gains(1, kp=-1.0, ki=0.0, kd=0.0, safe_speed=1.0, max_accel=1.0)
            assert link.board_errors == {"OUT_OF_RANGE": 1}
        finally:
            link.close()


def test_bit_errors_and_lost_bytes_are_counted_and_survived(tmp_path):
    faults = LineFaults(corrupt=2e-4, drop_bytes=2e-4, seed=3)
    with emulated(_board(), tmp_path, faults) as (runtime, path, _):
        device = _device(path)
        try:
            faults = _drive_to(device, Joints(4.0, 0.0, 0.0))
            _run(device, 1.0, lambda t: Joints(4.0, 0.0, 0.0))
            status = device.link_status(time.monotonic())
            assert status.crc_errors + sum(status.frame_errors.values()) > 0
            assert status.resyncs == status.crc_errors + sum(status.frame_errors.values())
            assert status.lost_frames > 0
            assert sum(status.board_errors.values()) > 0  # host->board corruption reported by the board
            assert abs(device.measured_js().T_mm - 4.0) < 0.3, faults  # the motion went on regardless
        finally:
            device.close()


def test_a_stall_latches_a_stale_fault_until_a_deliberate_resume(tmp_path):
    with emulated(_board(), tmp_path) as (runtime, path, events):
        device = _device(path, timeout="100ms")
        try:
            tick = lambda: (device.update(time.monotonic()), device.write(time.monotonic()))  # noqa: E731
            _run(device, 0.2)
            device.resume()  # a loaded machine may have stalled the homing itself
            runtime.stall(0.4)
            assert wait_until(lambda: any(e == "resumed" for e, _ in events), 20.0, tick)
            _run(device, 0.3)
            assert "serial:stale" in device.faults()
            assert device.link_status(time.monotonic()).stale >= 1  # the stall (a loaded machine may add one)
            device.resume()
            assert device.faults() == []
        finally:
            device.close()


def test_unplug_holds_then_rehomes_and_waits_for_a_new_engage(tmp_path):
    board = _board()
    with emulated(board, tmp_path) as (runtime, path, events):
        device = _device(path, timeout="100ms")
        try:
            _run(device, 0.5, lambda t: Joints(2.0 * t, 0.0, 0.0))
            runtime.unplug(1.0)
            tick = lambda: (device.update(time.monotonic()), device.write(time.monotonic()))  # noqa: E731
            assert wait_until(lambda: "serial:lost" in device.faults(), 5.0, tick)
            # within the watchdog of the board's unplug, with room for a loaded machine
            assert time.monotonic() - event_time(events, "unplugged") < 0.1 + 1.0
            device.resume()  # a re-engage while the port is gone changes nothing
            assert "serial:lost" in device.faults()
            assert wait_until(lambda: device.rehomes == 1, 60.0, tick), device.faults()
            assert board.power_cycles == 1 and device.reading.homed
            assert {"serial:lost", "serial:rehoming"} <= set(device.faults())  # still latched: HOLD until re-engage
            device.resume()
            assert device.faults() == []
            faults = _drive_to(device, Joints(2.0, 0.0, 0.0))
            assert abs(device.measured_js().T_mm - 2.0) < 0.3, faults
            status = device.link_status(time.monotonic())
            assert status.disconnects == 1 and status.reconnects == 1 and status.connections == 2
        finally:
            device.close()
