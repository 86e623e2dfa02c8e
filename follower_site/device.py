"""The follower's device interfaces: the robot as the control loop sees it, its board, and what a
mechanism device reports. Implementations live beside them: sim_device.py (lag follower),
mechanism_device.py over mcu_sim.py (simulated board and plant)."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from telecath.core.joints import Forces, Joints


@runtime_checkable
class FollowerDevice(Protocol):
    """The follower robot as the control loop sees it (CRTK-like names).

    Positions in interface units (T mm, R deg, B deg). Each tick, as in ros2_control's
    read/update/write cycle: ``update(now)`` advances a simulation or reads the hardware, the core
    decides on that reading (``servo_jp``/``hold``), then ``write(now)`` sends the result to the
    device. Both must return quickly.
    """

    def measured_js(self) -> Joints:
        """Measured joint positions."""

    def setpoint_js(self) -> Joints:
        """The setpoint the device is currently servoing to."""

    def servo_jp(self, setpoint: Joints) -> None:
        """Servo towards a joint position setpoint."""

    def hold(self) -> None:
        """Stop at the current measured position."""

    def measured_jf(self) -> Forces:
        """Interaction forces to feed back to the master."""

    def update(self, now: float) -> None:
        """Advance to, or read the device at, monotonic time ``now`` (s)."""

    def write(self, now: float) -> None:
        """Send what this tick decided to the device (a no-op for a device that servos itself)."""

    def close(self) -> None:
        """Release the device."""


# --------------------------------------------------------------------------- follower mechanisms
# The handler + feeder as the follower's microcontroller exposes them, and what a mechanism device
# reports beyond the FollowerDevice protocol.

SWITCHES: tuple[str, ...] = ("handler_rear", "handler_front", "cart_rear", "cart_front")


class GripState(str, enum.Enum):
    OPEN = "OPEN"  # confirmed open
    CLOSING = "CLOSING"
    CLOSED = "CLOSED"  # confirmed closed: holding the shaft
    OPENING = "OPENING"


class HomingPhase(str, enum.Enum):
    NOT_HOMED = "NOT_HOMED"
    RELEASE = "RELEASE"  # open both grippers: the shaft is loose while the axes search
    SEEK_SWITCHES = "SEEK_SWITCHES"  # handler and cart back onto their rear switches
    CLEAR_PROXIMITY = "CLEAR_PROXIMITY"  # rotations leave their sensor window if they start in it
    SEEK_PROXIMITY = "SEEK_PROXIMITY"  # rotate + to each sensor's rising edge: the rotational zero
    GO_HOME = "GO_HOME"  # move to T = 0, cart = 0, R = 0
    LOAD = "LOAD"  # close the forward gripper on the shaft
    DONE = "DONE"
    FAILED = "FAILED"


@dataclass(frozen=True)
class McuReading:
    """What the follower's board reports (calibrated joint units once homed).

    ``position``: 5 encoder readings in ``drives.DRIVE_KEYS`` order (handler T mm, R deg, B deg,
    cart T mm, feeder R deg); ``grippers``: (cart, forward); ``switches``: ``SWITCHES`` order;
    ``proximity``: (handler, feeder).
    """

    t: float
    position: tuple[float, ...]
    grippers: tuple[GripState, GripState]
    switches: tuple[bool, bool, bool, bool]
    proximity: tuple[bool, bool]
    homing: HomingPhase
    faults: tuple[str, ...] = ()

    @property
    def homed(self) -> bool:
        return self.homing == HomingPhase.DONE


@runtime_checkable
class FollowerMcu(Protocol):
    """The follower's microcontroller: a PID per drive, grippers, switches, sensors, homing."""

    def set_targets(self, position, velocity=None, accel=None) -> None:
        """Position targets (5, DRIVE_KEYS order) with velocity and acceleration feed-forward."""

    def set_grippers(self, cart_closed: bool, forward_closed: bool) -> None:
        """Close or open each gripper."""

    def hold(self) -> None:
        """Servo every drive at its current encoder position."""

    def home(self, timeout_s: float) -> bool:
        """Run the homing routine to the end; True when homed."""

    def step_to(self, now: float) -> None:
        """Advance (simulation) or poll (hardware) up to time ``now``."""

    def read(self) -> McuReading:
        """The latest reading."""


@runtime_checkable
class MechanismReporting(Protocol):
    """Optional extras of a follower device with a feeder (the follower site uses them if present)."""

    def faults(self) -> list[str]:
        """Mechanism faults latched since the last resume (e.g. ``limit:handler_front``)."""

    def resume(self) -> None:
        """Leave the mechanism's HOLD after a deliberate re-engage (clears latched faults)."""

    def feeder_status(self) -> dict:
        """Feeder phase, grippers, cart position: small, JSON-ready, cheap (called at state rate)."""

    def feeder_summary(self) -> dict:
        """Run totals: strokes, min grippers closed, max shaft strain, max rotation desync, faults."""
