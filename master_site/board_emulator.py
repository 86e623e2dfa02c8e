"""The master's board emulated: a simulated handle (any :class:`~master_site.device.MasterDevice`
simulation: the scripted operator, or the physical master held by an impedance hand) behind the
serial protocol, for ``telecath board-emulator --board master``.

It answers what a Mega running the master firmware answers: torque frames, configuration with
read-back, ping; and sends a MasterState every board tick. The motors go slack when no torque
frame arrived for ``HOST_TIMEOUT_S`` (fault bit host_timeout).
"""

from __future__ import annotations

import math
from typing import Callable

from master_site.device import MasterDevice
from master_site.serial_device import EXPECTED_COUNT_SIZE, MOTOR_TORQUE_LIMIT
from telecath.core.joints import Forces
from transport.serial.board_clock import board_time_us
from transport.serial.messages import (DUTY_FULL_SCALE, MASTER_FAULT_BITS, AxisConfig, BoardKind, ConfigGet, Error,
                                       ErrorCode, MasterState, MasterTorque, Message, Ping, Pong)

HOST_TIMEOUT_S = 0.1


class MasterBoard:
    """:class:`transport.serial.pty_board.BoardModel` of the master board around a simulated handle.

    ``make_device``: builds the handle at power-on (again after an unplug). The handle's clock
    starts with the host's first torque frame: a scripted operator starts when the master's loop
    starts driving the handle (as the in-process scripted master starts at the loop's first tick),
    not at the handshake and configuration read-back before it."""

    kind = BoardKind.MASTER

    def __init__(self, make_device: Callable[[], MasterDevice], rate_hz: float = 1000.0,
                 count_size: tuple[float, ...] = EXPECTED_COUNT_SIZE):
        self.make_device = make_device
        self.rate_hz = rate_hz
        self.count_size = count_size
        self.power_cycles = 0
        self._power_on()

    def _power_on(self) -> None:
        self.device = self.make_device()
        self.torque_limit = list(MOTOR_TORQUE_LIMIT)
        self.applied_seq = 0
        self._started = False
        self._last_torque_at: float | None = None
        self._faults = 0

    # ------------------------------------------------------------------ BoardModel
    def host_connected(self, now: float) -> None:
        pass

    def _start(self, now: float) -> None:
        if not self._started:
            self._started = True
            self.device.update(now)  # the handle's clock starts here

    def reset(self) -> None:
        self.power_cycles += 1
        self._power_on()

    def tick(self, now: float) -> MasterState:
        if self._started:
            if self._last_torque_at is not None and now - self._last_torque_at > HOST_TIMEOUT_S:
                self.device.servo_jf(Forces.ZERO)
                self._faults |= 1 << MASTER_FAULT_BITS.index("host_timeout")
                self._last_torque_at = None
            self.device.update(now)
        q = self.device.measured_js().as_tuple()
        counts = tuple(int(round(v / s)) for v, s in zip(q, self.count_size))
        return MasterState(board_time_us=board_time_us(now), applied_seq=self.applied_seq,
                           counts=counts, buttons=int(self.device.pedal_pressed()), faults=self._faults)

    def handle(self, message: Message, seq: int, now: float) -> list[Message]:
        if isinstance(message, Ping):
            return [Pong(request_seq=seq, board=int(self.kind), nonce=message.nonce, data=message.data[:32])]
        if isinstance(message, MasterTorque):
            if any(abs(d) > DUTY_FULL_SCALE for d in message.duty):
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=message.TYPE, detail=0)]
            self._start(now)
            scale = 1.0 if message.enable else 0.0
            self.device.servo_jf(Forces(*(scale * d / DUTY_FULL_SCALE * lim
                                          for d, lim in zip(message.duty, self.torque_limit))))
            self.applied_seq = seq
            self._last_torque_at = now
            self._faults &= ~(1 << MASTER_FAULT_BITS.index("host_timeout"))
            return []
        if isinstance(message, ConfigGet):
            if not 0 <= message.index < 3:
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=message.TYPE, detail=0)]
            return [self.axis_config(message.index, seq)]
        if isinstance(message, AxisConfig):
            i = message.index
            if not 0 <= i < 3:
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=message.TYPE, detail=1)]
            limit = message.torque_limit
            if not (math.isfinite(limit) and 0.0 < limit <= MOTOR_TORQUE_LIMIT[i] * (1 + 1e-6)):
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=message.TYPE, detail=3)]
            self.torque_limit[i] = limit
            return [self.axis_config(i, seq)]
        return [Error(request_seq=seq, code=ErrorCode.UNKNOWN_TYPE, offending_type=message.TYPE)]

    def axis_config(self, i: int, seq: int = 0) -> AxisConfig:
        return AxisConfig(request_seq=seq, index=i, count_size=self.count_size[i], torque_limit=self.torque_limit[i])


__all__ = ["MasterBoard", "HOST_TIMEOUT_S"]
