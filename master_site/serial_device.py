"""The master handle's board (the Mega: three encoders, the foot pedal, three reaction motors)
over a serial line (docs/serial.md); implements :class:`~master_site.device.MasterDevice`.

Positions are the board's encoder counts × each axis's count size (read back at connect);
velocities their finite difference over the board's clock through a first-order low-pass, as the
simulated haptic master does. Forces go out as motor duty, a fraction of each motor's torque limit.

Safety: while the link is down or stale the pedal reads released, so the master core leaves
ENGAGED (CLUTCH: no commands, the follower's watchdog holds it). After a reconnection the pedal
counts as pressed only once it has been seen released: a fresh press, a new engage.
"""

from __future__ import annotations

import math

from master_site.haptic_device import MASTER_AXES
from telecath.core.coupling import FORCE_SI, POSITION_SI
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from telecath.core.status import SerialLinkStatus
from transport.serial.messages import DUTY_FULL_SCALE, AxisConfig, BoardKind, ConfigGet, MasterState, MasterTorque
from transport.serial.port import BoardRefused, BoardTimeout, PortSpec, SerialLink

FLAG = "--master-device"
AXIS_NAMES = ("T", "R", "B")
COUNT_SIZE_TOLERANCE = 1e-6
# what the host expects of the Mega (the paper's tab:motors, master columns; master_site/haptic_device.py)
EXPECTED_COUNT_SIZE = tuple(a.count / s for a, s in zip(MASTER_AXES, POSITION_SI))  # mm, deg, deg per count
MOTOR_TORQUE_LIMIT = tuple(a.force_limit / s for a, s in zip(MASTER_AXES, FORCE_SI))  # N, mN·m, mN·m


class SerialMasterDevice:
    """The handle on its board; ``velocity_cutoff_hz`` filters the encoders' finite difference."""

    def __init__(self, link: SerialLink, velocity_cutoff_hz: float = 40.0,
                 expected_count_size: tuple[float, ...] = EXPECTED_COUNT_SIZE):
        self.link = link
        self.expected_count_size = expected_count_size
        self._cutoff = velocity_cutoff_hz
        self.axes: list[AxisConfig] = []
        self._connection = link.connection
        self._armed = True  # the pedal counts; False after a reconnection until it is seen released
        self._state: MasterState | None = None
        self._t_board: float | None = None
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
                reply = self.link.request(ConfigGet(index=i))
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
            self._t_board = None
        latest = link.latest()
        if latest is None or latest[0] is self._state:
            return
        state = latest[0]
        self._state = state
        q = [c * a.count_size for c, a in zip(state.counts, self.axes)]
        t = state.board_time_us * 1e-6
        if self._t_board is not None:
            dt = (state.board_time_us - round(self._t_board * 1e6)) % (1 << 32) * 1e-6
            if dt > 0:
                alpha = 1.0 - math.exp(-2 * math.pi * self._cutoff * dt)
                for i in range(3):
                    self._v[i] += alpha * ((q[i] - self._q[i]) / dt - self._v[i])
        else:
            self._v = [0.0, 0.0, 0.0]
        self._t_board, self._q = t, q
        self._pedal = bool(state.buttons & 1)
        if not self._pedal:
            self._armed = True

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
