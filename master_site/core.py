"""The master's behaviour, without transport or clocks: :class:`MasterCore`.

One tick: ``step(now, inbox, reading) -> MasterOutput`` takes the newest follower feedback and the
handle's reading and returns the command to send, the reaction force for the handle's motors and
the mode transitions that happened. The site (:mod:`master_site.site`) and the lockstep harness
(:mod:`telecath.experiments.lockstep`) only move messages and readings in and out.

Modes (``MasterMode``):

* IDLE: not engaged yet. Pedal down with fresh feedback of a follower at rest (not ENGAGED) -> ENGAGING.
* ENGAGING: the mapping is indexed to where the follower is (it never jumps) and engaged commands
  go out on a new epoch; the follower confirming that epoch -> ENGAGED. When the follower engaged on a
  later command (the first ones lost), it reports the offset it holds and the mapping moves by it once.
* ENGAGED: following. Pedal up (when it clutches every DOF) -> CLUTCH.
* CLUTCH: the operator repositions the handle; pedal down -> ENGAGING.
* FOLLOWER_HOLD: the follower held on our epoch (or never confirmed the engage). Leaving needs a
  deliberate new engage: the pedal pressed again, or (simulated operator) ``auto_reengage_s`` later,
  on feedback of a follower at rest.
* FOLLOWER_LOST: no feedback for ``lost_after_s``; fresh feedback again -> FOLLOWER_HOLD.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import msgspec

from master_site import mapping
from master_site.haptics import MasterHaptics
from telecath.core.coupling import DEFAULT_PARAMS, packet_to_wire
from telecath.core.joints import MAX_ENGAGE_JUMP, Forces, JointLimits, Joints
from telecath.core.loop import elapsed_tick
from telecath.core.machine import ModeHooks, ModeMachine, Transition
from telecath.core.messages import Feedback, MasterCommand, Mode


class MasterMode(str, enum.Enum):
    IDLE = "IDLE"
    ENGAGING = "ENGAGING"
    ENGAGED = "ENGAGED"
    CLUTCH = "CLUTCH"
    FOLLOWER_HOLD = "FOLLOWER_HOLD"
    FOLLOWER_LOST = "FOLLOWER_LOST"


TRANSITIONS: dict[MasterMode, frozenset[MasterMode]] = {
    MasterMode.IDLE: frozenset({MasterMode.ENGAGING}),
    MasterMode.ENGAGING: frozenset({MasterMode.ENGAGED, MasterMode.CLUTCH, MasterMode.FOLLOWER_HOLD,
                                    MasterMode.FOLLOWER_LOST}),
    MasterMode.ENGAGED: frozenset({MasterMode.CLUTCH, MasterMode.FOLLOWER_HOLD, MasterMode.FOLLOWER_LOST}),
    MasterMode.CLUTCH: frozenset({MasterMode.ENGAGING, MasterMode.FOLLOWER_LOST}),
    MasterMode.FOLLOWER_HOLD: frozenset({MasterMode.ENGAGING, MasterMode.FOLLOWER_LOST}),
    MasterMode.FOLLOWER_LOST: frozenset({MasterMode.FOLLOWER_HOLD}),
}
SENDING = (MasterMode.ENGAGING, MasterMode.ENGAGED)  # commands go out engaged, the handle feels the follower


@dataclass(frozen=True)
class MasterCoreConfig:
    rate_hz: float = 1000.0
    scale: Joints = Joints(1.0, 1.0, 1.0)  # follower = scale * master (per DOF), 1:1 by default
    auto_reengage_s: float | None = 0.25  # simulated operator: re-press the pedal this long after a follower HOLD
    feedback_timeout_s: float = 0.2  # older feedback renders no force and does not index an engage
    lost_after_s: float = 0.25  # no feedback for this long (well past the follower's watchdog): lost
    engage_timeout_s: float = 1.0  # the follower must confirm an engage within this plus the round trip
    coupling: str = "direct"  # telecath.core.coupling.CouplingKind: direct | wave | tdpa
    coupling_params: tuple = DEFAULT_PARAMS
    pedal_dofs: tuple[bool, bool, bool] = mapping.PEDAL_DOFS_DEFAULT  # DOFs the pedal clutches (T, R)
    rate_limit: bool = False  # limit the setpoint rate to what the follower accepts (mapping.FOLLOWER_SPEED)
    follower_limits: JointLimits = JointLimits()  # setpoints stay in this range (the follower's default limits)
    control: str = "open"  # open: joint setpoints; closed: tip targets too (docs/closed_loop.md)
    max_engage_offset: Joints = MAX_ENGAGE_JUMP  # the largest engage offset a follower may report
    tip_space: mapping.TipSpace | None = None  # the design kinematics for control = "closed"


class MasterReading(msgspec.Struct, frozen=True):
    """The handle this tick: position (interface units), filtered velocity (per s), pedal."""

    handle: Joints
    velocity: Joints = Joints.ZERO
    pedal: bool = False


@dataclass
class MasterInbox:
    """``feedback``: follower feedback that arrived since the last tick, with receive times (s);
    ``rtt_s``: the measured round trip to the follower (None: not known yet); ``presence``: the
    follower's liveliness token appearing (True) or going (False) since the last tick."""

    feedback: Sequence[tuple[Feedback, float]] = ()
    rtt_s: float | None = None
    presence: Sequence[bool] = ()


@dataclass
class MasterOutput:
    command: MasterCommand
    force: Forces  # reaction on the handle (T N, R mN·m, B mN·m)
    events: list[Transition] = field(default_factory=list)


class MasterCore:
    """The master site's state machine, mapping and coupling port. Pure: times are passed in."""

    def __init__(self, session_id: str, config: MasterCoreConfig = MasterCoreConfig()):
        self.session_id = session_id
        self.config = config
        self.period = 1.0 / config.rate_hz
        self.mapping_config = mapping.MappingConfig(scale=config.scale, pedal_dofs=config.pedal_dofs,
                                                    max_speed=mapping.FOLLOWER_SPEED if config.rate_limit else None,
                                                    limits=config.follower_limits)
        self.mapping = mapping.initial_state(self.mapping_config)
        self.haptics = MasterHaptics(config.coupling, config.coupling_params)
        self.machine: ModeMachine[MasterMode] = ModeMachine("master", MasterMode.IDLE, TRANSITIONS, {
            MasterMode.ENGAGING: ModeHooks(enter=self._enter_engaging),
            MasterMode.FOLLOWER_HOLD: ModeHooks(enter=self._enter_follower_hold),
        }, context=lambda: (self.engage_epoch, self.session_id))
        self.seq = 0
        self.engage_epoch = 0
        self.setpoint = Joints.ZERO
        self.follower_id = ""  # the follower process the current engage was indexed against
        self.reindexed_for = 0  # the follower's engage (its engaging command's seq) the mapping is re-indexed for
        self._offset_refused_for = 0  # the engage whose reported offset was past max_engage_offset (counted once)
        self.feedback: tuple[Feedback, float] | None = None  # the newest, whoever the follower is bound to
        self._reading = MasterReading(Joints.ZERO)
        self._last_tick_at: float | None = None
        self._repressed = False  # the pedal went up and down again since FOLLOWER_HOLD was entered
        self._pedal_was = False
        self.dropped: Counter[str] = Counter()  # feedback the core would not use, by reason
        self.alarms: list[str] = []  # latched: what the operator must know (foreign_commands)
        self._follower_present: bool | None = None  # its liveliness token, as last reported (None: unknown)

    @property
    def mode(self) -> MasterMode:
        return self.machine.mode

    @property
    def sending(self) -> bool:
        return self.machine.mode in SENDING

    @property
    def coupling(self):
        return self.haptics.coupling

    def heartbeat_counts(self, session_id: str) -> bool:
        """A follower heartbeat feeds the round-trip estimate only when it is bound to us or unbound."""
        return session_id in (self.session_id, "")

    def feedback_age(self, now: float) -> float | None:
        return None if self.feedback is None else now - self.feedback[1]

    # ------------------------------------------------------------------ the tick
    def step(self, now: float, inbox: MasterInbox, reading: MasterReading) -> MasterOutput:
        dt = elapsed_tick(self._last_tick_at, now, self.period)  # for the coupling
        self._last_tick_at = now
        self._reading = reading
        self._take_feedback(inbox.feedback)
        if reading.pedal and not self._pedal_was and self.mode == MasterMode.FOLLOWER_HOLD:
            self._repressed = True
        self._pedal_was = reading.pedal
        if inbox.presence:
            self._follower_present = inbox.presence[-1]
        self._transitions(now, reading, inbox.rtt_s or 0.0, any(not alive for alive in inbox.presence))
        velocity = port_velocity = Joints.ZERO
        if self.sending:
            self._reindex()
            self.mapping, self.setpoint, velocity, port_velocity = mapping.step(
                self.mapping_config, self.mapping, reading.handle, reading.velocity, reading.pedal, self.period)
        self.seq += 1
        command = MasterCommand(session_id=self.session_id, seq=self.seq, t_send=now, setpoint=self.setpoint,
                                velocity=velocity, engaged=self.sending, clutch=not reading.pedal,
                                engage_epoch=self.engage_epoch,
                                coupling=packet_to_wire(self.coupling.kind, self.coupling.packets),
                                follower_id=self.follower_id, engage_seq=self.reindexed_for, **self._tip_fields())
        return MasterOutput(command, self._render(now, port_velocity, dt, inbox.rtt_s), self.machine.take_events())

    def _tip_fields(self) -> dict:
        """Closed-loop commands carry the tip target of the setpoint (tip-space teleoperation)."""
        if self.config.control != "closed" or self.config.tip_space is None:
            return {}
        return {"control": "closed", "tip_target_cm": self.config.tip_space.tip_target(self.setpoint)}

    def _take_feedback(self, arrived: Sequence[tuple[Feedback, float]]) -> None:
        """Keep the newest feedback (by seq; a restarted follower, with a new id, starts its seq again).

        Feedback bound to another master still says where the follower is (a new master indexes on
        it after a crash); only feedback bound to us confirms an engage, reports a HOLD or renders."""
        for fb, t_recv in arrived:
            if not fb.is_finite():
                self.dropped["feedback:not_finite"] += 1
                continue
            if fb.session_id == self.session_id and fb.command_seq > self.seq and "foreign_commands" not in self.alarms:
                self.alarms.append("foreign_commands")  # the follower applied a command we never sent
            current = self.feedback
            if current is None or fb.follower_id != current[0].follower_id or fb.seq > current[0].seq:
                self.feedback = (fb, t_recv)

    def _ours(self, fb: Feedback | None) -> bool:
        return fb is not None and fb.session_id == self.session_id and fb.engage_epoch == self.engage_epoch

    def _transitions(self, now: float, reading: MasterReading, rtt_s: float, follower_gone: bool) -> None:
        mode, cfg, go = self.mode, self.config, self.machine.go
        age = self.feedback_age(now)
        fresh = age is not None and age <= cfg.feedback_timeout_s
        if mode == MasterMode.FOLLOWER_LOST:
            heard_since = self.feedback is not None and self.feedback[1] > self.machine.since
            if fresh and heard_since and self._follower_present is not False:
                go(now, MasterMode.FOLLOWER_HOLD, "follower_back")
            return
        if mode != MasterMode.IDLE and (follower_gone or (age is not None and age > cfg.lost_after_s)):
            go(now, MasterMode.FOLLOWER_LOST, "follower_gone" if follower_gone else "feedback_timeout")
            return
        if mode in SENDING:
            self._sending_transitions(now, reading, rtt_s)
        elif reading.pedal and fresh and self._at_rest() and self._may_engage(now):
            go(now, MasterMode.ENGAGING, "pedal_pressed" if mode != MasterMode.FOLLOWER_HOLD else "reengage")

    def _sending_transitions(self, now: float, reading: MasterReading, rtt_s: float) -> None:
        mode, cfg, go = self.mode, self.config, self.machine.go
        fb = self.feedback[0] if self.feedback is not None else None
        if not reading.pedal and all(cfg.pedal_dofs):
            go(now, MasterMode.CLUTCH, "pedal_released")
        elif fb is not None and fb.follower_id != self.follower_id:
            go(now, MasterMode.FOLLOWER_HOLD, "follower_restarted")
        elif self._ours(fb) and fb.mode == Mode.HOLD:
            go(now, MasterMode.FOLLOWER_HOLD, "follower_hold")
        elif mode == MasterMode.ENGAGING and self._ours(fb) and fb.mode == Mode.ENGAGED:
            go(now, MasterMode.ENGAGED, "follower_engaged")
        elif mode == MasterMode.ENGAGING and now - self.machine.since > cfg.engage_timeout_s + rtt_s:
            go(now, MasterMode.FOLLOWER_HOLD, "engage_timeout")

    def _reindex(self) -> None:
        """Once per follower engage: when the follower engaged on a command away from where it stood (the
        engage's first commands were lost while the hand moved on), it follows our setpoints less that
        offset; move the mapping by it so our setpoints are the follower's, and say so in the commands."""
        fb = self.feedback[0] if self.feedback is not None else None
        if not (self._ours(fb) and fb.follower_id == self.follower_id and fb.engage_offset is not None
                and fb.engage_seq != self.reindexed_for):
            return
        limit = self.config.max_engage_offset.as_tuple()
        if any(abs(v) > lim for v, lim in zip(fb.engage_offset.as_tuple(), limit)):
            if fb.engage_seq != self._offset_refused_for:  # no follower's gate allows it: not ours to take
                self.dropped["feedback:engage_offset"] += 1
                self._offset_refused_for = fb.engage_seq
            return
        self.mapping = mapping.reindex(self.mapping, fb.engage_offset)
        self.haptics.shift(Joints.ZERO - fb.engage_offset)
        self.reindexed_for = fb.engage_seq

    def _at_rest(self) -> bool:
        """Out of IDLE or FOLLOWER_HOLD, an engage waits for feedback showing the follower standing
        still (not ENGAGED), so it indexes where the follower is. Feedback of a follower still ENGAGED
        can be content from before its HOLD that a healed link delivers late: indexing on it would
        jump by what the follower moved since. (A clutch re-engages on live feedback, as before.)"""
        if self.mode not in (MasterMode.IDLE, MasterMode.FOLLOWER_HOLD):
            return True
        return self.feedback is not None and self.feedback[0].mode != Mode.ENGAGED

    def _may_engage(self, now: float) -> bool:
        if self.mode != MasterMode.FOLLOWER_HOLD:
            return True
        auto = self.config.auto_reengage_s
        return self._repressed or (auto is not None and now - self.machine.since >= auto)

    def _enter_engaging(self, now: float, reason: str) -> None:
        """Index: the first engaged setpoint is exactly where the follower is (closed control: the setpoint
        whose tip target it tracks, when its feedback says one)."""
        fb = self.feedback[0]
        self.engage_epoch += 1
        self.follower_id = fb.follower_id
        self.reindexed_for = 0
        closed = self.config.control == "closed" and fb.tip_setpoint is not None
        self.mapping = mapping.engage(self.mapping_config, self.mapping, self._reading.handle,
                                      fb.tip_setpoint if closed else fb.measured)
        self.haptics.start()  # every engaged spell starts here, indexed afresh

    def _enter_follower_hold(self, now: float, reason: str) -> None:
        self._repressed = False

    def _render(self, now: float, port_velocity: Joints, dt: float, rtt_s: float | None) -> Forces:
        """The coupling's master port: fresh feedback -> reaction on the handle (power-consistent with the scale)."""
        if not self.sending:
            return Forces.ZERO
        age = self.feedback_age(now)
        fb = self.feedback[0] if age is not None and age <= self.config.feedback_timeout_s else None
        if fb is not None and fb.session_id not in (self.session_id, ""):
            fb = None  # the follower is still bound to another master: its force is not ours to feel
        return self.haptics.render(None if fb is None else fb.seq, None if fb is None else fb.force,
                                   None if fb is None else fb.coupling, port_velocity, dt,
                                   self.mapping.scale.as_tuple(), self.mapping.clutched, rtt_s,
                                   (now, self.setpoint))

    def set_scale(self, dof: int, value: float) -> None:
        """Change one DOF's mapping scale while running; the setpoint does not jump."""
        self.mapping = mapping.set_scale(self.mapping, self._reading.handle, dof, value)
