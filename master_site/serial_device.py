"""The master handle's board (the Mega: three encoders, the foot pedal, three reaction motors)
over a serial line (docs/serial.md); implements :class:`~master_site.device.MasterDevice`.

Positions are the board's encoder counts × each axis's count size (read back at connect), through
the master's encoder estimator (:class:`master_site.encoder.EncoderFit`, the simulated handle's
too): per axis the least-squares line through the last 30 ms of the board's clock. Its slope is the
velocity (a per-tick difference is one count per ms or nothing, which no low-pass makes a speed);
the line at the board time of the host's tick is the position. So the handle is read where it is at
the tick, between counts, and not where it was when its last state left the board: a state that
reached the host a few ms late (a loaded host, USB frames delivering two states at once or none)
does not make the next command jump, which the follower would drop as an implied over-speed. The
line is followed at most ``MAX_EXTRAPOLATION_S`` past the newest state. Forces go out as motor
duty, a fraction of each motor's torque limit.

Safety: while the link is down or stale the pedal reads released, so the master core leaves
ENGAGED (CLUTCH: no commands, the follower's watchdog holds it). After a reconnection the pedal
counts as pressed only once it has been seen released: a fresh press, a new engage.
"""

from __future__ import annotations

import math

from master_site.encoder import EncoderFit
from master_site.haptic_device import MASTER_AXES
from telecath.core.coupling import FORCE_SI, POSITION_SI
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from telecath.core.status import SerialLinkStatus
from transport.serial.messages import DUTY_FULL_SCALE, AxisConfig, BoardKind, ConfigGet, MasterState, MasterTorque
from transport.serial.board_clock import BoardClock, BoardTimeEstimate
from transport.serial.port import BoardRefused, BoardTimeout, PortSpec, SerialLink

FLAG = "--master-device"
AXIS_NAMES = ("T", "R", "B")
COUNT_SIZE_TOLERANCE = 1e-6
CONFIG_READ_RETRIES = 3  # a read-back lost to a corrupted frame is asked again (the read changes nothing)
MAX_EXTRAPOLATION_S = 0.020  # the encoder line is followed this far past the newest state, no further
# what the host expects of the Mega (the paper's tab:motors, master columns; master_site/haptic_device.py)
EXPECTED_COUNT_SIZE = tuple(a.count / s for a, s in zip(MASTER_AXES, POSITION_SI))  # mm, deg, deg per count
MOTOR_TORQUE_LIMIT = tuple(a.force_limit / s for a, s in zip(MASTER_AXES, FORCE_SI))  # N, mN·m, mN·m


class SerialMasterDevice:
    """The handle on its board; position and velocity from its encoder counts by :class:`EncoderFit`."""

    def __init__(self, link: SerialLink, expected_count_size: tuple[float, ...] = EXPECTED_COUNT_SIZE):
        self.link = link
        self.expected_count_size = expected_count_size
        self.axes: list[AxisConfig] = []
        self._connection = link.connection
        self._armed = True  # the pedal counts; False after a reconnection until it is seen released
        self._state: MasterState | None = None
        self._clock = BoardClock()
        self._board_time = BoardTimeEstimate()
        self._fit = EncoderFit()
        self._q = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._pedal = False
        self._healthy = False
        self.last_force = Forces.ZERO
        self.check_config()

    def check_config(self) -> None:
        """Read every axis back; a board whose count sizes differ is a UserError."""
        axes = []
        for i, name in enumerate(AXIS_NAMES):
            try:
                reply = self.link.request(ConfigGet(index=i), retries=CONFIG_READ_RETRIES)
            except (BoardTimeout, BoardRefused) as exc:
                raise UserError(f"{FLAG} {self.link.spec.text}: reading axis {name}'s configuration: {exc}") from None
            if not isinstance(reply, AxisConfig) or not math.isclose(reply.count_size, self.expected_count_size[i],
                                                                     rel_tol=COUNT_SIZE_TOLERANCE):
                raise UserError(f"{FLAG} {self.link.spec.text}: the board's {name} axis reads "
                                f"{getattr(reply, 'count_size', None)!r} per count, the host expects "
                                f"{self.expected_count_size[i]:.6g} (a different handle or firmware)")
            axes.append(reply)
        self.axes = axes

    # ------------------------------------------------------------------ MasterDevice
    def measured_js(self) -> Joints:
        return Joints.of(self._q)

    def measured_jv(self) -> Joints:
        return Joints.of(self._v)

    def pedal_pressed(self) -> bool:
        return self._healthy and self._armed and self._pedal

    def servo_jf(self, force: Forces) -> None:
        duty = []
        for f, axis in zip(force.as_tuple(), self.axes):
            fraction = f / axis.torque_limit if math.isfinite(f) else 0.0
            duty.append(int(round(max(-1.0, min(1.0, fraction)) * DUTY_FULL_SCALE)))
        self.last_force = Forces(*(d / DUTY_FULL_SCALE * a.torque_limit for d, a in zip(duty, self.axes)))
        self.link.send(MasterTorque(duty=tuple(duty), enable=1))

    def update(self, now: float) -> None:
        link = self.link
        self._healthy = link.healthy(now)
        if link.connection != self._connection:  # a reconnected board: a fresh pedal press is needed
            self._connection = link.connection
            self._armed = False
            self._clock = BoardClock()
            self._board_time = BoardTimeEstimate()
            self._fit.reset()
        latest = link.latest()
        if latest is None:
            return
        if latest[0] is not self._state:
            state = latest[0]
            self._state = state
            t_board = self._clock.seconds(state.board_time_us)
            self._board_time.observe(t_board, latest[1])
            self._v = self._fit.update(t_board, [c * a.count_size for c, a in zip(state.counts, self.axes)])
            self._pedal = bool(state.buttons & 1)
            if not self._pedal:
                self._armed = True
        newest, at = self._fit.newest_t, self._board_time.board_time(link.clock())
        if newest is not None and at is not None:
            self._q = self._fit.position(min(max(at, newest), newest + MAX_EXTRAPOLATION_S))

    def close(self) -> None:
        self.link.send(MasterTorque(duty=(0, 0, 0), enable=0))
        self.link.close()

    def link_status(self, now: float) -> SerialLinkStatus:
        return self.link.status(now)


def is_serial(text: str | None) -> bool:
    return str(text or "").startswith("serial:")


def device_from_spec(text: str) -> SerialMasterDevice:
    """The handle on the board of ``--master-device serial:PATH[,baud=N]`` (a UserError if it is not there)."""
    spec = PortSpec.parse(text, FLAG)
    link = SerialLink.open(spec, BoardKind.MASTER, FLAG, MasterState)
    try:
        return SerialMasterDevice(link)
    except BaseException:
        link.close()
        raise


__all__ = ["SerialMasterDevice", "device_from_spec", "is_serial", "EXPECTED_COUNT_SIZE", "MOTOR_TORQUE_LIMIT"]
