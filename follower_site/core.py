"""The follower's behaviour, without transport or clocks: :class:`FollowerCore`.

One tick: ``step(now, inbox, reading) -> FollowerOutput`` takes the master commands and presence
changes that arrived since the last tick and the device's reading, and returns the feedback to
send, what the device must do and the mode transitions that happened. The command gate
(:mod:`follower_site.safety`), the haptic port, mechanism faults and HOLD all live here; the
site (:mod:`follower_site.site`) and the lockstep harness (:mod:`telecath.experiments.lockstep`)
only move messages and readings in and out.

Modes (``Mode``): IDLE → ENGAGED ⇄ CLUTCH; any of those → HOLD on the watchdog, the bound master's
liveliness going, or a mechanism fault; HOLD → ENGAGED only on a new engage epoch; any → FAULT on
a reading that cannot be trusted (a non-finite encoder value), which only a restart leaves.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import msgspec

from follower_site.haptics import FollowerHaptics
from follower_site.safety import CommandGate, SafetyConfig, Verdict
from telecath.core.joints import DOF_NAMES, Forces, Joints
from telecath.core.machine import ModeHooks, ModeMachine, Transition
from telecath.core.messages import CouplingPacket, Feedback, MasterCommand, Mode, TrackerSample
from telecath.core.status import FollowerEngage, HoldEvent, NamedJoints

TRANSITIONS: dict[Mode, frozenset[Mode]] = {
    Mode.IDLE: frozenset({Mode.ENGAGED, Mode.HOLD, Mode.FAULT}),
    Mode.ENGAGED: frozenset({Mode.CLUTCH, Mode.HOLD, Mode.FAULT}),
    Mode.CLUTCH: frozenset({Mode.ENGAGED, Mode.HOLD, Mode.FAULT}),
    Mode.HOLD: frozenset({Mode.ENGAGED, Mode.FAULT}),
    Mode.FAULT: frozenset(),
}
FOLLOWING = (Mode.ENGAGED, Mode.CLUTCH)  # bound to a master that is expected to keep sending
MAX_PRESENCE = 64  # master liveliness tokens remembered (oldest forgotten first)


@dataclass(frozen=True)
class FollowerCoreConfig:
    safety: SafetyConfig = SafetyConfig()
    alive_grace_s: float = 1.0  # a master that sent a valid command this recently counts as alive
    hold_events_kept: int = 100  # the newest HOLD and engage entries kept for the summary (HOLDs all counted)


class FollowerReading(msgspec.Struct, frozen=True):
    """What the device reports this tick (interface units)."""

    measured: Joints
    force: Forces = Forces.ZERO
    setpoint: Joints | None = None  # what the device servos to now (None: the measured position)
    mechanism_faults: tuple[str, ...] = ()  # latched since the last resume (a device with a feeder)


@dataclass
class FollowerInbox:
    """What arrived since the last tick. ``commands``: (command, receive time s);
    ``presence``: (master session id, alive) liveliness changes; ``rtt_s``: measured round trip."""

    commands: Sequence[tuple[MasterCommand, float]] = ()
    presence: Sequence[tuple[str, bool]] = ()
    rtt_s: float | None = None
    tracker: Sequence[TrackerSample] = ()  # tip measurements that arrived (closed-loop control)


class DeviceCommand(msgspec.Struct, frozen=True):
    """What the device must do this tick: servo to ``servo``, ``hold`` where it is, ``resume`` its
    mechanism's latched HOLD (after a deliberate re-engage). Nothing set: leave it alone."""

    servo: Joints | None = None
    hold: bool = False
    resume: bool = False


@dataclass
class FollowerOutput:
    feedback: Feedback
    device: DeviceCommand
    events: list[Transition] = field(default_factory=list)
    accepted: list[tuple[MasterCommand, float]] = field(default_factory=list)  # passed the gate (link statistics)


class FollowerCore:
    """The follower site's state machine and everything it decides. Pure: times are passed in."""

    def __init__(self, config: FollowerCoreConfig = FollowerCoreConfig(), haptics: FollowerHaptics | None = None,
                 mechanism: bool = False, instance_id: str = "", tip_control=None):
        """haptics: the coupling's follower port (None: setpoints as sent); mechanism: the device
        reports latched faults in its reading and can resume; instance_id: this follower process
        (random per start: it engages only on commands indexed against it); tip_control: a
        :class:`follower_site.tip_control.TipController` for commands with ``control = "closed"``
        (None: such commands are followed open loop, by their joint setpoint)."""
        self.config = config
        self.instance_id = instance_id
        self.gate = CommandGate(config.safety, instance_id)
        self.haptics = haptics
        self.mechanism = mechanism
        self.machine: ModeMachine[Mode] = ModeMachine("follower", Mode.IDLE, TRANSITIONS, {
            Mode.HOLD: ModeHooks(enter=self._enter_hold),
            Mode.CLUTCH: ModeHooks(enter=self._enter_stop),
            Mode.FAULT: ModeHooks(enter=self._enter_stop),
            Mode.ENGAGED: ModeHooks(enter=self._enter_engaged),
        }, context=lambda: (self.gate.engage_epoch, self.gate.bound_session or ""))
        self.applied_seq = 0
        self.hold_since: float | None = None
        self.hold_reason: str | None = None
        self.hold_events: deque[HoldEvent] = deque(maxlen=config.hold_events_kept)
        self.engages: deque[FollowerEngage] = deque(maxlen=config.hold_events_kept)
        self.holds = 0
        self.faults: list[str] = []
        self.max_move_in_hold = Joints.ZERO
        self._alive: dict[str, bool] = {}  # master session id -> token present (insertion = age order)
        self._mech_faults_seen = 0
        self._hold_position: Joints | None = None
        self._measured = Joints.ZERO
        self._err_sq = [0.0, 0.0, 0.0]
        self._err_n = 0
        self._feedback_seq = 0
        self._device = _Pending()
        self.tip_control = tip_control
        self._tip_target: tuple[float, float, float] | None = None  # of the last applied closed-loop command
        self._tip_setpoint: Joints | None = None

    # ------------------------------------------------------------------ public state
    @property
    def mode(self) -> Mode:
        return self.machine.mode

    @property
    def bound_session(self) -> str | None:
        return self.gate.bound_session

    @property
    def engage_epoch(self) -> int:
        return self.gate.engage_epoch

    def master_alive(self, session_id: str, now: float) -> bool:
        """The bound master sent a valid command within ``alive_grace_s`` and its liveliness token,
        if one was seen, has not gone (a token alone, squatted or stale, keeps nobody bound)."""
        if self._alive.get(session_id) is False:
            return False
        last = self.gate.last_valid_at
        return last is not None and now - last < self.config.alive_grace_s

    def heartbeat_counts(self, session_id: str) -> bool:
        """A master heartbeat feeds the round-trip estimate only from the bound master (any, unbound)."""
        bound = self.gate.bound_session
        return bound is None or session_id == bound

    # ------------------------------------------------------------------ the tick
    def step(self, now: float, inbox: FollowerInbox, reading: FollowerReading) -> FollowerOutput:
        self._device = _Pending()
        self._measured = reading.measured
        self._note_presence(inbox.presence)
        if not reading.measured.is_finite():
            self.machine.go(now, Mode.FAULT, "sensor:not_finite")
        accepted: list[tuple[MasterCommand, float]] = []
        setpoint, coupling_in = self._take_commands(now, inbox.commands, reading.measured, accepted)
        self._check_master(now)
        if self.haptics is not None:
            setpoint = self.haptics.step(now, self.mode, self.gate.bound_session, self.gate.engage_epoch, setpoint,
                                         coupling_in, reading.measured, reading.force, inbox.rtt_s)
        if self.mechanism:
            self._check_mechanism(now, reading.mechanism_faults)
        if self.tip_control is not None:
            setpoint = self._tip_control_step(now, inbox.tracker, reading.measured, setpoint)
        if self.mode == Mode.ENGAGED and setpoint is not None:
            self._device.servo = setpoint
        self._account(reading)
        return FollowerOutput(self._feedback(now, reading), self._device.command(), self.machine.take_events(),
                              accepted)

    def _take_commands(self, now: float, commands, measured: Joints,
                       accepted: list) -> tuple[Joints | None, CouplingPacket | None]:
        setpoint = coupling_in = None
        for cmd, t_recv in commands:
            if self.mode == Mode.FAULT:
                self.gate.drop("fault")
                continue
            if self.mode in FOLLOWING and self.gate.watchdog_expired(t_recv):
                self.machine.go(now, Mode.HOLD, "watchdog")  # it expired before this command arrived
            verdict = self.gate.check(cmd, t_recv, self._engage_reference(cmd, measured), self.mode,
                                      lambda sid: self.master_alive(sid, now))
            if isinstance(verdict, Verdict):
                accepted.append((cmd, t_recv))
            if verdict is Verdict.RELEASE:
                if self.mode == Mode.ENGAGED:
                    self.machine.go(now, Mode.CLUTCH, "pedal_released")
            elif isinstance(verdict, Verdict):
                setpoint, coupling_in = self.gate.last_setpoint, cmd.coupling  # in the follower's frame
                if verdict is Verdict.ENGAGE:
                    self.machine.go(now, Mode.ENGAGED, f"engage:epoch {cmd.engage_epoch}")
                    self.engages.append(FollowerEngage(now, cmd.engage_epoch, cmd.seq, NamedJoints.of(measured),
                                                       NamedJoints.of(setpoint)))
                self.applied_seq = cmd.seq
                closed = cmd.control == "closed" and cmd.tip_target_cm is not None
                self._tip_target, self._tip_setpoint = (cmd.tip_target_cm, cmd.setpoint) if closed else (None, None)
        return setpoint, coupling_in

    def _engage_reference(self, cmd: MasterCommand, measured: Joints) -> Joints:
        """Where an engaging command must be (within max_engage_jump): the follower's joints, or, for a
        closed-loop command while the follower tracks a closed-loop setpoint, that setpoint (its tip
        target is where the tip is; the joints hold the controller's corrections, up to 6 mm / 14 deg)."""
        if cmd.control == "closed" and self._tip_setpoint is not None:
            return self._tip_setpoint
        return measured

    @property
    def tip_target(self) -> tuple[float, float, float] | None:
        """The tip target (world cm) of the last applied closed-loop command; None: following joints."""
        return self._tip_target

    @property
    def control(self) -> str:
        """open | closed | fallback | lost | waiting: how the follower tracks now (docs/closed_loop.md)."""
        if self.tip_control is None or self._tip_target is None:
            return "open"
        return self.tip_control.state

    def _tip_control_step(self, now: float, samples, measured: Joints, setpoint: Joints | None) -> Joints | None:
        """Closed loop: the controller's joints replace the setpoint every engaged tick; HOLD when the
        tracker has been gone past the controller's fallback time."""
        self.tip_control.observe(now, measured, samples)
        if self.mode != Mode.ENGAGED or self._tip_target is None:
            return setpoint
        out = self.tip_control.step(now, measured, self._tip_target, self._tip_setpoint)
        if out.state == "lost":
            self.machine.go(now, Mode.HOLD, "tracker_lost")
            return None
        return out.command

    def _note_presence(self, presence: Sequence[tuple[str, bool]]) -> None:
        for session_id, alive in presence:
            self._alive.pop(session_id, None)
            self._alive[session_id] = alive
            while len(self._alive) > MAX_PRESENCE:
                self._alive.pop(next(iter(self._alive)))

    def _check_master(self, now: float) -> None:
        if self.mode not in FOLLOWING:
            return
        if self._alive.get(self.gate.bound_session) is False:  # seen, then gone
            self.machine.go(now, Mode.HOLD, "master_gone")
        elif self.gate.watchdog_expired(now):
            self.machine.go(now, Mode.HOLD, "watchdog")

    def _check_mechanism(self, now: float, faults: tuple[str, ...]) -> None:
        """A newly latched feeder fault (limit switch, gripper timeout, desync) -> HOLD.

        On the tick of a re-engage the reading still shows the faults the resume will clear; one
        latched since the last tick wins over the resume."""
        if self._device.resume:
            if len(faults) <= self._mech_faults_seen:
                self._mech_faults_seen = 0
                return
            self._device.resume = False
        if len(faults) > self._mech_faults_seen:
            self._mech_faults_seen = len(faults)
            self.faults = list(faults)
            if self.mode == Mode.HOLD:
                self.hold_reason = f"feeder:{faults[-1]}"
            elif self.mode != Mode.FAULT:
                self.machine.go(now, Mode.HOLD, f"feeder:{faults[-1]}")

    # ------------------------------------------------------------------ mode hooks
    def _enter_hold(self, now: float, reason: str) -> None:
        self._device.hold = True
        self.hold_since, self.hold_reason = now, reason
        self._hold_position = self._measured
        self.max_move_in_hold = Joints.ZERO
        self.holds += 1
        self.hold_events.append(HoldEvent(now, reason, NamedJoints.of(self._measured)))

    def _enter_stop(self, now: float, reason: str) -> None:
        self._device.hold = True

    def _enter_engaged(self, now: float, reason: str) -> None:
        self.hold_since = self.hold_reason = None
        if self.tip_control is not None:
            self.tip_control.reset(self._measured)
        if self.mechanism:
            self._device.resume = True
            self.faults = []

    # ------------------------------------------------------------------ reporting
    def _account(self, reading: FollowerReading) -> None:
        if self.mode == Mode.ENGAGED:
            commanded = self._device.servo or reading.setpoint or reading.measured
            err = (commanded - reading.measured).as_tuple()
            for i in range(3):
                self._err_sq[i] += err[i] * err[i]
            self._err_n += 1
        elif self.mode == Mode.HOLD and self._hold_position is not None:
            moved = (reading.measured - self._hold_position).as_tuple()
            self.max_move_in_hold = Joints.of(max(abs(a), b) for a, b in zip(moved, self.max_move_in_hold.as_tuple()))

    def _feedback(self, now: float, reading: FollowerReading) -> Feedback:
        self._feedback_seq += 1
        return Feedback(session_id=self.gate.bound_session or "", seq=self._feedback_seq, t_send=now,
                        force=reading.force, measured=reading.measured, command_seq=self.applied_seq, mode=self.mode,
                        engage_epoch=self.gate.engage_epoch,
                        coupling=self.haptics.packet() if self.haptics is not None else None,
                        follower_id=self.instance_id, tip_setpoint=self._tip_setpoint,
                        engage_seq=self.gate.engage_seq, engage_offset=self.gate.engage_offset)

    def tracking_error_rms(self) -> dict[str, float | None]:
        """RMS of (setpoint - measured) per DOF over the ENGAGED ticks (interface units)."""
        if self._err_n == 0:
            return {name: None for name in DOF_NAMES}
        return {name: round(math.sqrt(v / self._err_n), 5) for name, v in zip(DOF_NAMES, self._err_sq)}


class _Pending:
    """The device command being built during one step."""

    __slots__ = ("servo", "hold", "resume")

    def __init__(self):
        self.servo: Joints | None = None
        self.hold = False
        self.resume = False

    def command(self) -> DeviceCommand:
        if self.hold and self.servo is None and not self.resume:
            return _HOLD
        if self.servo is None and not self.hold and not self.resume:
            return _NOTHING
        return DeviceCommand(servo=self.servo, hold=self.hold, resume=self.resume)


_HOLD = DeviceCommand(hold=True)
_NOTHING = DeviceCommand()
