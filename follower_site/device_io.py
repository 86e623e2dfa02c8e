"""The follower core's edges: a device's reading in, the core's device command out."""

from __future__ import annotations

from follower_site.core import DeviceCommand, FollowerReading
from follower_site.device import FollowerDevice


def read_follower(device: FollowerDevice, mechanism: bool) -> FollowerReading:
    """The core's view of the device this tick (after ``device.update``); ``mechanism``: the device
    is a ``MechanismReporting`` one (decided once: a Protocol check per tick is slow)."""
    faults = tuple(device.faults()) if mechanism else ()
    return FollowerReading(measured=device.measured_js(), force=device.measured_jf(), setpoint=device.setpoint_js(),
                           mechanism_faults=faults)


def apply_device_command(device: FollowerDevice, command: DeviceCommand) -> None:
    """Resume, then hold, then servo: a tick that re-engages resumes the mechanism before it moves."""
    if command.resume:
        device.resume()
    if command.hold:
        device.hold()
    if command.servo is not None:
        device.servo_jp(command.servo)

