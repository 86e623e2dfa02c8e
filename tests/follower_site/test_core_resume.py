"""An engage whose first commands are lost while the hand moves (a congested router after a partition's
heal): the follower engages where it stands and its setpoint never steps; the master re-indexes once.

Both cores run in process on one fake clock at 1 kHz, over a link with a one-way delay that can lose
the first engaging commands of an epoch and cut everything for a while (docs/protocol.md, "An engage never steps").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from follower_site.core import FollowerCore, FollowerCoreConfig, FollowerInbox
from follower_site.device_io import follower_tick
from follower_site.sim_device import LagFollowerDevice
from master_site.core import MasterCore, MasterCoreConfig, MasterInbox, MasterMode, MasterReading
from telecath.core.joints import Joints
from telecath.core.messages import Mode, decoder_for, encode

DT = 0.001
START = Joints(75.0, 10.0, 5.0)  # the follower, mid-range
HAND_VELOCITY = Joints(10.0, 12.0, 20.0)  # mm/s, deg/s, deg/s: a third to a quarter of the follower's limits
VMAX = FollowerCoreConfig().safety.limits.max_speed.as_tuple()
EXACT = 1e-9  # float slack (mm, deg)


@dataclass
class Link:
    """One-way delay ``delay_s``; loses the first ``lose`` engaging commands of epoch ``lose_epoch`` and
    everything sent while ``cut`` (a partition). Messages cross it encoded, as on the wire."""

    stream: str  # command | feedback
    delay_s: float
    lose: int = 0
    lose_epoch: int = 1
    cut: bool = False
    lost: list[int] = field(default_factory=list)  # seqs of the engaging commands lost
    _queue: list = field(default_factory=list)

    def send(self, now: float, message) -> None:
        if self.cut:
            return
        if (self.stream == "command" and message.engaged and message.engage_epoch == self.lose_epoch
                and len(self.lost) < self.lose):
            self.lost.append(message.seq)
            return
        self._queue.append((now + self.delay_s, encode(message)))

    def arrived(self, now: float) -> list:
        due = [m for t, m in self._queue if t <= now + EXACT]
        self._queue = [(t, m) for t, m in self._queue if t > now + EXACT]
        return [(decoder_for(self.stream).decode(m), now) for m in due]


class Pair:
    """A master whose hand moves at a constant velocity, a follower on a lagging simulated device."""

    def __init__(self, delay_s: float = 0.02, lose: int = 0, lose_epoch: int = 1):
        self.master = MasterCore("m1", MasterCoreConfig(auto_reengage_s=0.25))
        self.follower = FollowerCore(FollowerCoreConfig(), instance_id="f1")
        self.device = LagFollowerDevice(tau_s=0.005, initial=START)
        self.commands = Link("command", delay_s, lose, lose_epoch)
        self.feedback = Link("feedback", delay_s)
        self.now = 0.0
        self.servos: list[tuple[float, Joints]] = []  # (t, servo) of each tick it servoed
        self.applied: list[tuple[Joints, Joints]] = []  # (command setpoint, servo) on ticks it applied one command
        self.offsets_reported: list[Joints] = []

    def hand(self, t: float) -> Joints:
        return Joints.of(v * t for v in HAND_VELOCITY.as_tuple())

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            self.now += DT
            now = self.now
            m = self.master.step(now, MasterInbox(self.feedback.arrived(now)),
                                 MasterReading(self.hand(now), HAND_VELOCITY, pedal=True))
            self.commands.send(now, m.command)
            arrived = self.commands.arrived(now)
            out = follower_tick(self.follower, self.device, now, FollowerInbox(arrived))
            if out.device.servo is not None:
                self.servos.append((now, out.device.servo))
                if len(out.accepted) == 1:
                    self.applied.append((out.accepted[0][0].setpoint, out.device.servo))
            if out.feedback.engage_offset is not None:
                self.offsets_reported.append(out.feedback.engage_offset)
            self.feedback.send(now, out.feedback)

    def engage_of(self, epoch: int):
        return next(e for e in self.follower.engages if e.epoch == epoch)


def assert_no_step(servos, since: float) -> None:
    """From ``since`` on, the servo setpoint moves no faster than the follower's speed limits."""
    stretch = [(t, s) for t, s in servos if t >= since - EXACT]
    for (t0, a), (t1, b) in zip(stretch, stretch[1:]):
        for x, y, v, name in zip(a.as_tuple(), b.as_tuple(), VMAX, ("T", "R", "B")):
            assert abs(y - x) <= v * (t1 - t0) + EXACT, f"{name} stepped {y - x:+.4f} at t={t1:.3f} s"


def assert_engaged_where_it_stood(pair: Pair, epoch: int) -> float:
    """The engage tick servoed exactly where the follower stood; returns its time."""
    engage = pair.engage_of(epoch)
    t, servo = next(s for s in pair.servos if s[0] >= engage.t - EXACT)
    stood = Joints(engage.measured.T_mm, engage.measured.R_deg, engage.measured.B_deg)
    assert t == pytest.approx(engage.t) and servo == stood, (servo, stood)
    return t


def assert_reindexed(pair: Pair, epoch: int, lost_seqs: list[int]) -> None:
    """The follower engaged on the first command after the lost ones; the master moved its mapping by
    the hand's motion over them, once, and its setpoints are the follower's again."""
    engage = pair.engage_of(epoch)
    assert engage.command_seq == lost_seqs[-1] + 1
    lost_motion = HAND_VELOCITY.as_tuple()
    offset = pair.offsets_reported[0].as_tuple()
    for o, v in zip(offset, lost_motion):
        assert o == pytest.approx(v * len(lost_seqs) * DT, rel=0.02), (offset, len(lost_seqs))
    assert pair.master.reindexed_for == engage.command_seq and pair.follower.gate.engage_offset is None
    setpoint, servo = pair.applied[-1]
    assert setpoint == servo  # the master's frame is the follower's again: setpoints pass unchanged
    assert pair.master.alarms == [] and pair.master.mode == MasterMode.ENGAGED
    assert set(pair.follower.gate.drops) <= {"not_engaged"}, pair.follower.gate.drops  # the switch drops nothing


@pytest.mark.parametrize("lose", [5, 30])
def test_an_engage_whose_first_commands_are_lost_starts_where_the_follower_stands_and_never_steps(lose):
    pair = Pair(lose=lose)
    pair.run(0.5)
    assert pair.follower.mode == Mode.ENGAGED and pair.follower.engage_epoch == 1
    t = assert_engaged_where_it_stood(pair, 1)
    assert_no_step(pair.servos, t)
    assert_reindexed(pair, 1, pair.commands.lost)


def test_after_a_partition_the_reengage_whose_first_commands_are_lost_resumes_without_a_step():
    pair = Pair(lose=0)
    pair.run(0.3)  # engaged on epoch 1, following the hand
    assert pair.follower.mode == Mode.ENGAGED
    pair.commands.cut = pair.feedback.cut = True
    pair.run(0.4)
    assert pair.follower.mode == Mode.HOLD and pair.master.mode == MasterMode.FOLLOWER_LOST
    held_at = pair.device.measured_js()
    pair.commands.cut = pair.feedback.cut = False
    pair.commands.lose, pair.commands.lose_epoch = 40, 2  # the congested router drops the re-engage's first ones
    pair.run(0.8)
    assert pair.follower.mode == Mode.ENGAGED and pair.follower.engage_epoch == 2
    engage = pair.engage_of(2)
    assert engage.measured.T_mm == pytest.approx(held_at.T_mm, abs=1e-6)  # it engaged where it held
    t = assert_engaged_where_it_stood(pair, 2)
    assert_no_step(pair.servos, t)
    assert_reindexed(pair, 2, pair.commands.lost)


def test_an_engage_that_loses_nothing_changes_nothing():
    """Delay invariance: when the first engaging command arrives, the follower follows the master's
    setpoints as sent, from the first, and the master never re-indexes."""
    pair = Pair(delay_s=0.2)
    pair.run(1.0)
    assert pair.follower.mode == Mode.ENGAGED and pair.master.mode == MasterMode.ENGAGED
    assert pair.offsets_reported == [] and pair.master.reindexed_for == 0
    assert pair.applied and all(setpoint == servo for setpoint, servo in pair.applied)
    assert pair.engage_of(1).setpoint == pair.engage_of(1).measured
