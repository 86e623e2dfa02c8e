"""The follower's board emulated: the simulated Due (:class:`~follower_site.mcu_sim.McuSim`, its
PID, switches, sensors and homing, with its plant) behind the serial protocol, for
``telecath board-emulator --board follower`` (transport/serial/pty_board.py moves the bytes).

It answers what a Due running deploy/firmware's follower sketch answers: setpoints, hold,
homing, configuration with read-back, ping; and sends a FollowerState every board tick.
"""

from __future__ import annotations

import math

import numpy as np

from follower_site.device import GripState
from follower_site.drives import DRIVE_KEYS
from follower_site.mcu_sim import McuConfig, McuSim
from follower_site.device import HomingPhase
from transport.serial.board_clock import board_time_us, elapsed_us
from transport.serial.messages import (FOLLOWER_FAULT_BITS, GRIP_STATES, HOMING_PHASES, BoardKind, ConfigGet,
                                       DriveConfig, Error, ErrorCode, FollowerSetpoint, FollowerState, Hold, HomeStart,
                                       HomingStatus, Message, Ping, Pong)

SETPOINT_SPEED_FACTOR = 2.0  # a velocity feed-forward beyond this × the drive's safe speed is refused
MAX_GAIN = 1e4
_GRIP_CODE = {GripState(name): i for i, name in enumerate(GRIP_STATES)}
_PHASE_CODE = {HomingPhase(name): i for i, name in enumerate(HOMING_PHASES)}
_HOMING_BUSY = frozenset(HOMING_PHASES[1:7])


class FollowerBoard:
    """:class:`transport.serial.pty_board.BoardModel` of the follower board around an McuSim."""

    kind = BoardKind.FOLLOWER

    def __init__(self, config: McuConfig = McuConfig(), initial=None):
        self.config = config
        self.rate_hz = config.rate_hz
        self.mcu = McuSim(config, initial=initial)
        self.count_size = config.drives.array("resolution")
        self._safe = config.drives.array("safe_speed")
        self.applied_seq = 0
        self.power_cycles = 0

    def counters(self) -> dict:
        """For the emulator's stopped event: simulated board ticks skipped after a long stall of the process."""
        return {"lost_ticks": int(self.mcu.lost_ticks)}

    # ------------------------------------------------------------------ BoardModel
    def host_connected(self, now: float) -> None:
        pass

    def reset(self) -> None:
        """Power cycle: a new board on the same plant (encoders at zero, not homed)."""
        self.mcu = McuSim(self.config, initial=self.mcu.x.copy())
        self._safe = self.config.drives.array("safe_speed")
        self.applied_seq = 0
        self.power_cycles += 1

    def tick(self, now: float) -> FollowerState:
        self.mcu.step_to(now)
        return self.state()

    def handle(self, message: Message, seq: int, now: float) -> list[Message]:
        self.mcu.step_to(now)
        mcu = self.mcu
        if isinstance(message, Ping):
            return [Pong(request_seq=seq, board=int(self.kind), nonce=message.nonce, data=message.data[:32])]
        if isinstance(message, FollowerSetpoint):
            return self._setpoint(message, seq)
        if isinstance(message, Hold):
            if mcu.homing.value not in _HOMING_BUSY:
                mcu.hold()
            return []
        if isinstance(message, HomeStart):
            mcu.start_homing()
            return [self._homing_status(seq)]
        if isinstance(message, ConfigGet):
            if not 0 <= message.index < len(DRIVE_KEYS):
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=message.TYPE, detail=0)]
            return [self.drive_config(message.index, seq)]
        if isinstance(message, DriveConfig):
            return [self._set_config(message, seq)]
        return [Error(request_seq=seq, code=ErrorCode.UNKNOWN_TYPE, offending_type=message.TYPE)]

    # ------------------------------------------------------------------ messages
    def _setpoint(self, sp: FollowerSetpoint, seq: int) -> list[Message]:
        for field, values in enumerate((sp.position, sp.velocity, sp.accel)):
            if not all(math.isfinite(v) for v in values):
                return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=sp.TYPE, detail=field)]
        if np.any(np.abs(sp.velocity) > SETPOINT_SPEED_FACTOR * self._safe):
            return [Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=sp.TYPE, detail=1)]
        if self.mcu.homing.value in _HOMING_BUSY:
            return [Error(request_seq=seq, code=ErrorCode.BUSY, offending_type=sp.TYPE)]
        lead_us = elapsed_us(board_time_us(self.mcu.t or 0.0), sp.planned_at_us)
        self.mcu.set_targets(sp.position, sp.velocity, sp.accel, lead_s=lead_us * 1e-6)
        self.mcu.set_grippers(bool(sp.grippers & 1), bool(sp.grippers & 2))
        self.applied_seq = seq
        return []

    def state(self) -> FollowerState:
        mcu = self.mcu
        reading = mcu.read()
        counts = tuple(int(c) for c in np.round(np.asarray(reading.position) / self.count_size))
        moving = np.abs(mcu.v) > 1e-9
        at_limit = np.abs(mcu.v) >= 0.999 * self._safe
        homed = reading.homing == HomingPhase.DONE
        status = tuple(int(m) | int(a) << 1 | int(homed) << 2 for m, a in zip(moving, at_limit))
        g = reading.grippers
        io = sum(int(v) << i for i, v in enumerate(reading.switches + reading.proximity))
        faults, detail = 0, 0
        for fault in reading.faults:
            name, _, phase = fault.partition(":")
            if name in FOLLOWER_FAULT_BITS:
                faults |= 1 << FOLLOWER_FAULT_BITS.index(name)
                if name == "homing_timeout" and phase in HOMING_PHASES:
                    detail = HOMING_PHASES.index(phase)
        return FollowerState(board_time_us=board_time_us(reading.t), applied_seq=self.applied_seq,
                             counts=counts, drive_status=status, grippers=_GRIP_CODE[g[0]] | _GRIP_CODE[g[1]] << 2,
                             io=io, homing=_PHASE_CODE[reading.homing], faults=faults, fault_detail=detail)

    def _homing_status(self, seq: int) -> HomingStatus:
        mcu = self.mcu
        homed = int(sum(1 << i for i in range(5))) if mcu.homing == HomingPhase.DONE else 0
        fault = int(any(f.startswith("homing_timeout") for f in mcu.faults))
        return HomingStatus(request_seq=seq, phase=_PHASE_CODE[mcu.homing], homed_axes=homed, fault=fault)

    # ------------------------------------------------------------------ configuration
    # McuSim has no setter for its controller: its gain and limit arrays are set here, and read back
    # from the same arrays, so the read-back is what the simulated controller runs with.
    def drive_config(self, i: int, seq: int = 0) -> DriveConfig:
        mcu = self.mcu
        return DriveConfig(request_seq=seq, index=i, kp=float(mcu._kp[i]), ki=float(mcu._ki[i]), kd=float(mcu._kd[i]),
                           safe_speed=float(mcu._safe[i]), max_accel=float(mcu._amax_dt[i] / mcu.dt),
                           count_size=float(self.count_size[i]))

    def _set_config(self, c: DriveConfig, seq: int) -> Message:
        if not 0 <= c.index < len(DRIVE_KEYS):
            return Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=c.TYPE, detail=1)
        values = (c.kp, c.ki, c.kd, c.safe_speed, c.max_accel)
        for field, v in enumerate(values, start=2):
            if not (math.isfinite(v) and 0.0 <= v <= MAX_GAIN * (100 if field == 6 else 1)) or (
                    field in (2, 5, 6) and v <= 0.0):
                return Error(request_seq=seq, code=ErrorCode.OUT_OF_RANGE, offending_type=c.TYPE, detail=field)
        mcu, i = self.mcu, c.index
        mcu._kp[i], mcu._ki[i], mcu._kd[i], mcu._safe[i] = c.kp, c.ki, c.kd, c.safe_speed
        mcu._amax_dt[i] = c.max_accel * mcu.dt
        mcu._use_i, mcu._use_d = bool(np.any(mcu._ki)), bool(np.any(mcu._kd))
        self._safe = mcu._safe
        return self.drive_config(i, seq)


__all__ = ["FollowerBoard"]
