"""The master core's edge: a device's reading in (the force out is ``device.servo_jf``)."""

from __future__ import annotations

from master_site.core import MasterReading
from master_site.device import MasterDevice


def read_master(device: MasterDevice) -> MasterReading:
    """The core's view of the handle this tick (after ``device.update``)."""
    return MasterReading(handle=device.measured_js(), velocity=device.measured_jv(), pedal=device.pedal_pressed())
