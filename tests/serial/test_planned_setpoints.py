"""Protocol version 2: a FollowerSetpoint carries the board time of the state it was planned on
(``planned_at_us``), and the board starts its targets that far along their feed-forward, so a
setpoint that waited a tick or two for the board drives the reference one in time would have."""

from __future__ import annotations

import numpy as np
import pytest

from follower_site.board_emulator import FollowerBoard
from follower_site.drives import FollowerDrives, HANDLER_B, HANDLER_R
from follower_site.mcu_sim import McuConfig, McuSim
from follower_site.serial_device import SerialFollowerMcu
from transport.serial.board_clock import elapsed_us
from transport.serial.messages import ConfigGet, DriveConfig, FollowerSetpoint, FollowerState
from transport.serial.port import PortSpec

CONFIG = McuConfig()
DT = 1.0 / CONFIG.rate_hz
EXT = CONFIG.extrapolation_s
RAMP = np.array([0.0, 30.0, 20.0, 0.0, 0.0])  # deg/s on handler R and the knob


def _homed() -> McuSim:
    mcu = McuSim(CONFIG, initial=np.array([1.0, -3.0, 0.0, 0.5, -2.0]))
    assert mcu.home()
    return mcu


def test_a_setpoint_planned_two_ticks_ago_starts_two_ticks_along_its_ramp():
    mcu = _homed()
    start = np.array(mcu.read().position)
    mcu.set_targets(start, RAMP, lead_s=2 * DT)
    target, v_ff, _ = mcu._interpolated()
    assert target == pytest.approx(start + RAMP * 2 * DT, abs=1e-12)
    assert v_ff == pytest.approx(RAMP)


def test_a_late_setpoint_still_brakes_only_the_full_window_after_it_arrived():
    mcu = _homed()
    start = np.array(mcu.read().position)
    mcu.set_targets(start, RAMP, lead_s=2 * DT)
    arrived = mcu.t
    mcu.step_to(arrived + EXT + 1e-9)  # the window's last tick: still on the ramp
    target, v_ff, _ = mcu._interpolated()
    assert target == pytest.approx(start + RAMP * (EXT + 2 * DT), abs=1e-9) and v_ff == pytest.approx(RAMP)
    mcu.step_to(mcu.t + DT + 1e-9)  # one tick past it: braking
    _, v_ff, a_ff = mcu._interpolated()
    assert abs(v_ff[HANDLER_R]) < RAMP[HANDLER_R] and a_ff[HANDLER_R] < 0.0


def test_the_lead_is_capped_at_the_window_and_a_stamp_from_the_future_counts_as_none():
    mcu = _homed()
    start = np.array(mcu.read().position)
    mcu.set_targets(start, RAMP, lead_s=1.0)  # planned on a state a second old
    assert mcu._interpolated()[0] == pytest.approx(start + RAMP * EXT, abs=1e-12)
    mcu.set_targets(start, RAMP, lead_s=-0.5)
    assert mcu._interpolated()[0] == pytest.approx(start, abs=1e-12)


def test_board_time_differences_cross_the_32_bit_wrap():
    assert elapsed_us(5_000, 3_000) == 2_000
    assert elapsed_us(500, 0xFFFFFFFF - 1_499) == 2_000  # the clock wrapped between the two
    assert elapsed_us(3_000, 5_000) == -2_000


def test_the_emulated_board_leads_a_setpoint_by_its_age_on_the_board_clock():
    board = FollowerBoard(CONFIG)
    board.mcu.t = 12.0  # a board that has run 12 s (homing is not needed for the reference)
    now_us = board.state().board_time_us
    for planned_ago_us, lead_s in ((0, 0.0), (1_000, 0.001), (2_000, 0.002), (40_000, EXT), (-3_000, 0.0)):
        sp = FollowerSetpoint((0.0,) * 5, tuple(RAMP), (0.0,) * 5, grippers=0,
                              planned_at_us=(now_us - planned_ago_us) & 0xFFFFFFFF)
        assert board.handle(sp, seq=7, now=12.0) == []
        assert board.mcu._interpolated()[0][HANDLER_B] == pytest.approx(RAMP[HANDLER_B] * lead_s, abs=1e-9), (
            planned_ago_us)


class _FakeLink:
    """Just enough of transport.serial.port.SerialLink: config read-backs, one state, sent frames kept."""

    def __init__(self, drives: FollowerDrives):
        self.spec = PortSpec("/dev/fake", text="serial:/dev/fake")
        self.connected = True
        self.sent: list = []
        self._sizes = drives.array("resolution")
        self._state: tuple[FollowerState, float] | None = None

    def request(self, message, timeout_s: float = 0.5, retries: int = 0):
        assert isinstance(message, ConfigGet)
        return DriveConfig(request_seq=1, index=message.index, kp=1.0, ki=0.0, kd=0.0, safe_speed=10.0,
                           max_accel=100.0, count_size=float(self._sizes[message.index]))

    def send(self, message, handshake: bool = False) -> int:
        self.sent.append(message)
        return len(self.sent)

    def deliver(self, board_time_us: int) -> None:
        self._state = (FollowerState(board_time_us=board_time_us, applied_seq=0, counts=(0,) * 5,
                                     drive_status=(0,) * 5, grippers=0, io=0, homing=7, faults=0, fault_detail=0),
                       0.0)

    def latest(self):
        return self._state


def test_the_driver_stamps_each_setpoint_with_the_state_the_mechanism_read():
    drives = FollowerDrives()
    link = _FakeLink(drives)
    mcu = SerialFollowerMcu(link, drives)
    link.deliver(4_000_000_123)
    mcu.step_to(0.0)
    mcu.set_targets((1.0,) * 5, (2.0,) * 5)
    link.deliver(4_000_001_123)  # a newer state arrives after the targets were planned
    mcu.set_grippers(True, False)  # a gripper change resends the same targets at once
    first, resent = link.sent
    assert first.planned_at_us == resent.planned_at_us == 4_000_000_123
    assert resent.grippers == 1 and resent.position == first.position
    mcu.step_to(0.0)
    mcu.set_targets((1.5,) * 5)
    assert link.sent[-1].planned_at_us == 4_000_001_123
