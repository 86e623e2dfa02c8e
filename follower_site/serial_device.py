"""The follower's board over a serial line (docs/serial.md): :class:`SerialFollowerMcu` implements
:class:`~follower_site.device.FollowerMcu` on a :class:`transport.serial.port.SerialLink`, so the
mechanism device (sequencer, feeder) runs on a real Due or on ``telecath board-emulator`` exactly
as it runs on the in-process :class:`~follower_site.mcu_sim.McuSim`.

:class:`SerialMechanismDevice` is that mechanism device plus the link's own safety: a lost port or
a stale state (no state for the link's timeout) latches a ``serial:*`` fault, so the follower core
goes to HOLD; when the port comes back the board is checked (kind, count sizes) and homed again,
off the loop thread, before anything moves; only a deliberate re-engage then clears the faults.
"""

from __future__ import annotations

import math
import threading
import time

import msgspec

from follower_site.device import GripState, HomingPhase, McuReading
from follower_site.drives import DRIVE_KEYS, FollowerDrives
from follower_site.mechanism_device import MechanismConfig, MechanismFollowerDevice, config_from_args, follower_limits
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits, Joints
from telecath.core.status import SerialLinkStatus
from transport.serial.messages import (FOLLOWER_FAULT_BITS, GRIP_STATES, HOMING_PHASES, BoardKind, ConfigGet,
                                       DriveConfig, FollowerSetpoint, FollowerState, Hold, HomeStart)
from transport.serial.board_clock import BoardClock
from transport.serial.port import BoardRefused, BoardTimeout, PortSpec, SerialLink

FLAG = "--follower-device"
COUNT_SIZE_TOLERANCE = 1e-6  # relative: the board sends float32
HOMING_TIMEOUT_S = 120.0
CONFIG_READ_RETRIES = 3  # a read-back lost to a corrupted frame is asked again (the read changes nothing)
_GRIPS = tuple(GripState(name) for name in GRIP_STATES)
_PHASES = tuple(HomingPhase(name) for name in HOMING_PHASES)
_ZERO5 = (0.0,) * 5


def reading_from_state(state: FollowerState, t: float, count_size: tuple[float, ...]) -> McuReading:
    """A FollowerState frame as the mechanism sees a board: calibrated units, enums, fault names."""
    faults = []
    for bit, name in enumerate(FOLLOWER_FAULT_BITS):
        if state.faults >> bit & 1:
            detail = f":{HOMING_PHASES[state.fault_detail]}" if name == "homing_timeout" and state.fault_detail < len(
                HOMING_PHASES) else ""
            faults.append(name + detail)
    io = state.io
    return McuReading(
        t=t, position=tuple(c * s for c, s in zip(state.counts, count_size)),
        grippers=(_GRIPS[state.grippers & 3], _GRIPS[state.grippers >> 2 & 3]),
        switches=(bool(io & 1), bool(io & 2), bool(io & 4), bool(io & 8)), proximity=(bool(io & 16), bool(io & 32)),
        homing=_PHASES[state.homing] if state.homing < len(_PHASES) else HomingPhase.FAILED, faults=tuple(faults))


class SerialFollowerMcu:
    """The follower's board over a serial link; implements :class:`follower_site.device.FollowerMcu`.

    ``drives``: what the host expects of the board (count sizes are checked at every connection)."""

    def __init__(self, link: SerialLink, drives: FollowerDrives = FollowerDrives()):
        self.link = link
        self.count_size = tuple(float(r) for r in drives.array("resolution"))
        self._clock = BoardClock()
        self._state: FollowerState | None = None
        self._reading = McuReading(t=0.0, position=_ZERO5, grippers=(GripState.OPEN, GripState.OPEN),
                                   switches=(False,) * 4, proximity=(False, False), homing=HomingPhase.NOT_HOMED)
        self._grippers = 0
        self._last_setpoint: FollowerSetpoint | None = None
        self.config: list[DriveConfig] = []
        self.check_config()
        self.step_to(0.0)

    # ------------------------------------------------------------------ connection checks
    def check_config(self) -> None:
        """Read every drive's configuration back; a board whose count sizes differ is a UserError."""
        config = []
        for i, key in enumerate(DRIVE_KEYS):
            try:
                reply = self.link.request(ConfigGet(index=i), retries=CONFIG_READ_RETRIES)
            except (BoardTimeout, BoardRefused) as exc:
                raise UserError(f"{FLAG} {self.link.spec.text}: reading drive {key}'s configuration: {exc}") from None
            expected = self.count_size[i]
            if not isinstance(reply, DriveConfig) or not math.isclose(reply.count_size, expected,
                                                                      rel_tol=COUNT_SIZE_TOLERANCE):
                got = getattr(reply, "count_size", None)
                raise UserError(f"{FLAG} {self.link.spec.text}: the board's {key} counts {got!r} per count, the "
                                f"host's drives {expected:.6g} (a different mechanism or firmware)")
            config.append(reply)
        self.config = config
        self._clock = BoardClock()  # a (re)connected board's clock starts afresh

    def set_gains(self, index: int, kp: float, ki: float, kd: float, safe_speed: float, max_accel: float) -> DriveConfig:
        """Set one drive's gains and limits; the board's read-back (raises BoardRefused when refused)."""
        reply = self.link.request(DriveConfig(request_seq=0, index=index, kp=kp, ki=ki, kd=kd, safe_speed=safe_speed,
                                              max_accel=max_accel, count_size=0.0))
        self.config[index] = reply
        return reply

    # ------------------------------------------------------------------ FollowerMcu
    def set_targets(self, position, velocity=None, accel=None) -> None:
        """Targets planned on the newest state read: the setpoint carries that state's board time."""
        self._last_setpoint = FollowerSetpoint(
            tuple(position), _ZERO5 if velocity is None else tuple(velocity), _ZERO5 if accel is None else tuple(accel),
            grippers=self._grippers, planned_at_us=self._state.board_time_us if self._state is not None else 0)
        self.link.send(self._last_setpoint)

    def set_grippers(self, cart_closed: bool, forward_closed: bool) -> None:
        bits = int(bool(cart_closed)) | int(bool(forward_closed)) << 1
        if bits != self._grippers:
            self._grippers = bits
            if self._last_setpoint is not None:  # every setpoint carries them; a change goes out at once
                self._last_setpoint = msgspec.structs.replace(self._last_setpoint, grippers=bits)
                self.link.send(self._last_setpoint)

    def hold(self) -> None:
        self.link.send(Hold())

    def start_homing(self) -> None:
        self._last_setpoint = None
        self.link.request(HomeStart())

    def home(self, timeout_s: float = HOMING_TIMEOUT_S) -> bool:
        """Run the board's homing routine (wall-clock time); True when the board reports DONE."""
        try:
            self.start_homing()
        except (BoardTimeout, BoardRefused):
            return False
        t_seen = self.link.clock()  # states after the HomingStatus reply show the routine running
        deadline = time.monotonic() + timeout_s
        finished = (HOMING_PHASES.index("DONE"), HOMING_PHASES.index("FAILED"))
        while time.monotonic() < deadline:
            latest = self.link.wait_state(t_seen, min(1.0, max(0.0, deadline - time.monotonic())))
            if latest is None:
                if not self.link.connected:
                    return False
                continue
            t_seen = latest[1]
            if latest[0].homing in finished:
                self.step_to(0.0)
                return self._reading.homing == HomingPhase.DONE
        return False

    def step_to(self, now: float) -> None:
        """Take the newest state from the link (the board runs on its own clock; ``now`` is unused)."""
        latest = self.link.latest()
        if latest is None or latest[0] is self._state:
            return
        state = latest[0]
        self._state = state
        self._reading = reading_from_state(state, self._clock.seconds(state.board_time_us), self.count_size)

    def read(self) -> McuReading:
        return self._reading

    def link_status(self, now: float) -> SerialLinkStatus:
        return self.link.status(now)

    def close(self) -> None:
        self.link.close()


class SerialMechanismDevice(MechanismFollowerDevice):
    """The mechanism on a serial board, with the link's faults and re-homing after a reconnection."""

    def __init__(self, config: MechanismConfig, mcu: SerialFollowerMcu):
        super().__init__(config, mcu)
        self.serial = mcu
        self._link_faults: list[str] = []  # latched until a deliberate re-engage finds the link healthy
        self._connection = mcu.link.connection
        self._rehoming: threading.Thread | None = None
        self._rehome_error: str | None = None
        self._bad_spell = False
        self.rehomes = 0

    def _latch(self, fault: str) -> None:
        if fault not in self._link_faults:
            self._link_faults.append(fault)

    def update(self, now: float) -> None:
        link = self.serial.link
        healthy = link.healthy(now)
        if not link.connected:
            self._latch("serial:lost")  # also when a stale spell came first (a loaded host notices staleness first)
        elif not healthy and not self._bad_spell:
            self._latch("serial:stale")
        self._bad_spell = not healthy
        if self._rehoming is not None:
            if self._rehoming.is_alive():
                self.serial.step_to(now)
                return
            self._rehoming = None
            if self._rehome_error is not None:
                self._latch(f"serial:{self._rehome_error}")
        elif link.connected and link.connection != self._connection:
            self._connection = link.connection
            self._start_rehoming()
            return
        if link.connected:
            super().update(now)

    def write(self, now: float) -> None:
        """The sequencer's targets to the board, unless the port is down or a worker re-homes."""
        if self._rehoming is None and self.serial.link.connected:
            super().write(now)

    def _start_rehoming(self) -> None:
        """A reconnected board: check it and home it again on a worker thread (seconds of motion)."""
        self._latch("serial:rehoming")
        self._rehome_error = None

        def rehome() -> None:
            try:
                self.serial.check_config()
                MechanismFollowerDevice.home(self, HOMING_TIMEOUT_S)
                self.rehomes += 1
            except (UserError, RuntimeError, BoardTimeout, BoardRefused) as exc:
                self._rehome_error = "rehome_failed"
                self.rehome_failure = str(exc)

        self._rehoming = threading.Thread(target=rehome, name="follower-rehome", daemon=True)
        self._rehoming.start()

    # the loop's commands wait while a worker re-homes (it replaces the sequencer's state)
    def servo_jp(self, setpoint: Joints) -> None:
        if self._rehoming is None:
            super().servo_jp(setpoint)

    def hold(self) -> None:
        if self._rehoming is None:
            super().hold()

    def faults(self) -> list[str]:
        return super().faults() + self._link_faults

    def resume(self) -> None:
        """Clear the link's faults only when the link is healthy and the board homed again."""
        link = self.serial.link
        if self._rehoming is not None or self._rehome_error is not None or not link.healthy(link.clock()):
            return
        self._link_faults.clear()
        super().resume()

    def link_status(self, now: float) -> SerialLinkStatus:
        return self.serial.link_status(now)

    def close(self) -> None:
        self.serial.close()


# --------------------------------------------------------------------------- CLI glue (telecath follower)
def is_serial(args) -> bool:
    return str(getattr(args, "follower_device", "") or "").startswith("serial:")


def serial_limits(args, limits: JointLimits = JointLimits()) -> JointLimits:
    """The safety gate's joint limits: the mechanism's, for a mechanism on a serial board too."""
    return config_from_args(args, limits).limits if is_serial(args) else follower_limits(args, limits)


def device_from_args(args, limits: JointLimits, fallback):
    """The mechanism on the serial board of ``--follower-device serial:PATH`` (homed), else ``fallback``."""
    if not is_serial(args):
        return fallback
    spec = PortSpec.parse(args.follower_device, FLAG)
    config = config_from_args(args, limits)
    link = SerialLink.open(spec, BoardKind.FOLLOWER, FLAG, FollowerState)
    try:
        device = SerialMechanismDevice(config, SerialFollowerMcu(link, config.drives))
        device.home(HOMING_TIMEOUT_S)
    except RuntimeError as exc:
        link.close()
        raise UserError(f"{FLAG} {spec.text}: {exc}") from None
    except BaseException:
        link.close()
        raise
    return device


__all__ = ["SerialFollowerMcu", "SerialMechanismDevice", "BoardClock", "reading_from_state", "device_from_args",
           "serial_limits", "is_serial"]
