"""The master handle's board (the Mega: three encoders, the foot pedal, three reaction motors)
over a serial line (docs/serial.md); implements :class:`~master_site.device.MasterDevice`.

Positions are the board's encoder counts × each axis's count size (read back at connect);
velocities the least-squares slope of the counts over the last 30 ms of the board's clock
(:class:`EncoderVelocity`): a per-tick difference is one count per ms or nothing, which no low-pass
makes a speed. Forces go out as motor duty, a fraction of each motor's torque limit.

Safety: while the link is down or stale the pedal reads released, so the master core leaves
ENGAGED (CLUTCH: no commands, the follower's watchdog holds it). After a reconnection the pedal
counts as pressed only once it has been seen released: a fresh press, a new engage.
"""

from __future__ import annotations

import math
from collections import deque


from master_site.haptic_device import MASTER_AXES
from telecath.core.coupling import FORCE_SI, POSITION_SI
from telecath.core.errors import UserError
from telecath.core.joints import Forces, Joints
from telecath.core.status import SerialLinkStatus
from transport.serial.messages import DUTY_FULL_SCALE, AxisConfig, BoardKind, ConfigGet, MasterState, MasterTorque
from transport.serial.board_clock import BoardClock
from transport.serial.port import BoardRefused, BoardTimeout, PortSpec, SerialLink

FLAG = "--master-device"
AXIS_NAMES = ("T", "R", "B")
COUNT_SIZE_TOLERANCE = 1e-6
CONFIG_READ_RETRIES = 3  # a read-back lost to a corrupted frame is asked again (the read changes nothing)
# what the host expects of the Mega (the paper's tab:motors, master columns; master_site/haptic_device.py)
EXPECTED_COUNT_SIZE = tuple(a.count / s for a, s in zip(MASTER_AXES, POSITION_SI))  # mm, deg, deg per count
MOTOR_TORQUE_LIMIT = tuple(a.force_limit / s for a, s in zip(MASTER_AXES, FORCE_SI))  # N, mN·m, mN·m


class EncoderVelocity:
    """Velocity from quantized encoder positions: per axis, the least-squares slope of the positions
    over the last ``window_s`` of board time (from the newest state the host saw at or before its
    start, so the fit spans the window even when the host saw few states). A per-tick difference is one count per ms or nothing
    (86 deg/s for one count of R), which a low-pass only smears; over a 30 ms line fit the count noise
    is under 1 deg/s on R and 1 mm/s on T, at the price of a 15 ms lag (the slope is the window's
    middle's).

    ``update(t, q)``: board time (s) and positions (3 axes, units); returns the velocities (units/s)."""

    def __init__(self, window_s: float = 0.030):
        self.window_s = window_s
        self._samples: deque[tuple[float, list[float]]] = deque()
        self._last = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self._samples.clear()
        self._last = [0.0, 0.0, 0.0]

    def update(self, t: float, q: list[float]) -> list[float]:
        samples = self._samples
        if samples and t <= samples[-1][0]:
            return self._last  # no newer board time: the same estimate
        samples.append((t, q))
        while len(samples) > 2 and samples[1][0] <= t - self.window_s:
            samples.popleft()  # keep one sample at or before the window's start: a host that saw no state
            # for a while still fits over the whole window, not over the last two states a ms apart
        n = len(samples)
        if n < 2:
            return self._last
        t_mean = sum(s[0] for s in samples) / n
        dts = [s[0] - t_mean for s in samples]
        spread = sum(d * d for d in dts)
        velocity = []
        for axis in range(len(q)):
            q_mean = sum(s[1][axis] for s in samples) / n
            velocity.append(sum(d * (s[1][axis] - q_mean) for d, s in zip(dts, samples)) / spread)
        self._last = velocity
        return velocity


class SerialMasterDevice:
    """The handle on its board; velocities from its encoder counts by :class:`EncoderVelocity`."""

    def __init__(self, link: SerialLink, expected_count_size: tuple[float, ...] = EXPECTED_COUNT_SIZE):
        self.link = link
        self.expected_count_size = expected_count_size
        self.axes: list[AxisConfig] = []
        self._connection = link.connection
        self._armed = True  # the pedal counts; False after a reconnection until it is seen released
        self._state: MasterState | None = None
        self._clock = BoardClock()
        self._velocity = EncoderVelocity()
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
            self._velocity.reset()
        latest = link.latest()
        if latest is None or latest[0] is self._state:
            return
        state = latest[0]
        self._state = state
        q = [c * a.count_size for c, a in zip(state.counts, self.axes)]
        self._v = self._velocity.update(self._clock.seconds(state.board_time_us), q)
        self._q = q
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


__all__ = ["EncoderVelocity", "SerialMasterDevice", "device_from_spec", "is_serial", "EXPECTED_COUNT_SIZE", "MOTOR_TORQUE_LIMIT"]
