"""The follower core's edges: a device's reading in, the core's device command out."""

from __future__ import annotations

from follower_site.core import DeviceCommand, FollowerCore, FollowerInbox, FollowerOutput, FollowerReading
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



def follower_tick(core: FollowerCore, device: FollowerDevice, now: float, inbox: FollowerInbox) -> FollowerOutput:
    """One follower tick: the device is read at ``now``, the core decides, its command is applied and
    written. A device that acted on its old setpoint before the core decided would move towards it
    for a tick after a host stall (the follower crept 0.1 mm in HOLD)."""
    device.update(now)
    out = core.step(now, inbox, read_follower(device, core.mechanism))
    apply_device_command(device, out.device)
    device.write(now)
    return out
