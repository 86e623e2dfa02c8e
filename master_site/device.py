"""The master's device interface. Implementations live beside it: sim_device.py (a scripted
operator) and haptic_device.py (the simulated physical master held by an impedance hand)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from telecath.core.joints import Forces, Joints


@runtime_checkable
class MasterDevice(Protocol):
    """The catheter-handle-shaped master as the control loop sees it.

    Positions of the handle (T mm on the master rail, R deg, knob B deg); reaction
    forces rendered by its motors (T N, R and B mN·m).
    """

    def measured_js(self) -> Joints:
        """Handle joint positions."""

    def measured_jv(self) -> Joints:
        """Handle joint velocities (per second)."""

    def pedal_pressed(self) -> bool:
        """Foot pedal: pressed engages translation and rotation."""

    def servo_jf(self, force: Forces) -> None:
        """Render a reaction force/torque on the handle (clipped to the motors' limits)."""

    def update(self, now: float) -> None:
        """Advance to monotonic time ``now`` (s)."""

    def close(self) -> None:
        """Release the device."""
