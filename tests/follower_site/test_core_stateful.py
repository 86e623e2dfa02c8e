"""FollowerCore under random inbox sequences (hypothesis.stateful): the safety invariants hold after every tick.

The machine drives a core whose simulated device follows its servo commands (at most the speed limit per
tick; HOLD stops it where it is) with the traffic two masters and an intruder can produce: valid commands,
stale and late ones, duplicates, reorderings, losses, pedal releases, engages near and far, a fresh seq on an
older epoch, time jumps past the watchdog and the alive grace, liveliness changes, feeder faults and a sensor
glitch. After every tick it
checks what the core told the device and which transitions it reported, against this test's own model of
what arrived (never against the core's own bookkeeping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, precondition, rule

from follower_site.core import FOLLOWING, FollowerCore, FollowerCoreConfig, FollowerInbox, FollowerReading
from follower_site.safety import SafetyConfig
from telecath.core.joints import Joints
from telecath.core.messages import MasterCommand, Mode

CONFIG = FollowerCoreConfig(safety=SafetyConfig())
SAFETY = CONFIG.safety
LIMITS = SAFETY.limits
VMAX = LIMITS.max_speed.as_tuple()
JUMP = SAFETY.max_engage_jump.as_tuple()
START = Joints(75.0, 0.0, 0.0)  # mid-range: moves either way stay in the joint limits
TRANSIT = 0.002  # the link's usual one-way time (s)
STOPPED = (Mode.HOLD, Mode.CLUTCH, Mode.FAULT)  # entering these must tell the device to hold
FEEDER_FAULTS = ("limit:handler_front", "gripper_timeout:cart", "desync:translation", "cart_return_timeout")
REL = 1e-9  # float slack on the gate's own comparisons

tick_dt = st.floats(0.001, 0.02)
fraction = st.floats(-1.0, 1.0)
fractions = st.tuples(fraction, fraction, fraction)


def move_toward(position: Joints, target: Joints, dt: float) -> Joints:
    """The simulated device: each DOF moves toward its target by at most its speed limit × dt."""
    return Joints.of(p + max(-v * dt, min(v * dt, t - p))
                     for p, t, v in zip(position.as_tuple(), target.as_tuple(), VMAX))


@dataclass
class Master:
    """One master site as the follower's link sees it: its seq, epoch, pedal and setpoint."""

    session: str
    seq: int = 0
    epoch: int = 0
    engaged: bool = False
    setpoint: Joints = START
    t_send: float = 0.0  # of its newest (non-stale) command

    def command(self, t_send: float, setpoint: Joints | None = None, epoch: int | None = None,
                engaged: bool | None = None) -> MasterCommand:
        self.seq += 1
        return MasterCommand(session_id=self.session, seq=self.seq, t_send=t_send,
                             setpoint=self.setpoint if setpoint is None else setpoint,
                             engaged=self.engaged if engaged is None else engaged,
                             engage_epoch=self.epoch if epoch is None else epoch)

    def next(self, t_send: float, moves: tuple[float, float, float]) -> MasterCommand:
        """Its next command: following (a move of at most the speed limit since its last one) or pedal up."""
        if self.engaged:
            dt = min(max(t_send - self.t_send, 0.0), 0.02)
            self.setpoint = LIMITS.clamp(Joints.of(s + f * v * dt for s, f, v in
                                                   zip(self.setpoint.as_tuple(), moves, VMAX)))
        self.t_send = t_send
        return self.command(t_send)


def _key(c: MasterCommand) -> tuple:
    return (c.session_id, c.seq, c.engage_epoch, c.engaged, c.t_send, c.setpoint.as_tuple())


class FollowerCoreMachine(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.core = FollowerCore(CONFIG, mechanism=True)
        self.now = 0.0
        self.measured = START  # the device's position ...
        self.target = START  # ... and what it servos to
        self.faults: tuple[str, ...] = ()  # latched on the device until a resume
        self.glitch = False  # the next reading is non-finite
        self.masters = {"m1": Master("m1"), "m2": Master("m2")}
        self.tokens: dict[str, bool] = {}  # liveliness as announced to the core
        self.history: list[MasterCommand] = []  # everything any master produced (delivered or not)
        self.in_flight: list[MasterCommand] = []  # held back by the link, delivered later
        self.last_valid: float | None = None  # receive time of the newest command the gate accepted
        self.applied: dict[str, tuple[int, int]] = {}  # session -> (newest seq, newest epoch) servoed
        self.prev_servo: MasterCommand | None = None  # the command servoed last, in this ENGAGED stretch
        self.prev_servo_at: Joints | None = None  # ... and where it sent the device
        # an engage starts where the device is; the engaging setpoint's distance from there is taken off
        # the epoch's setpoints, kept in the limits (these masters never re-index: MasterCommand.engage_seq
        # stays 0)
        self.engage_offset = Joints.ZERO
        self.event_seq = 0
        self.ticks = 0

    # ------------------------------------------------------------------ helpers
    def bound_master(self) -> Master:
        return self.masters.get(self.core.bound_session or "m1", self.masters["m1"])

    def other(self) -> Master:
        return self.masters["m2" if self.bound_master().session == "m1" else "m1"]

    def produced(self, cmd: MasterCommand) -> MasterCommand:
        self.history.append(cmd)
        return cmd

    def tick(self, dt: float, commands=(), presence=()) -> None:
        """One follower tick ``dt`` after the last: the device moves, the core steps, the invariants are checked."""
        self.now += dt
        self.ticks += 1
        self.measured = move_toward(self.measured, self.target, dt)
        measured = Joints(math.nan, *self.measured.as_tuple()[1:]) if self.glitch else self.measured
        self.glitch = False
        for session, alive in presence:
            self.tokens[session] = alive
        before = (self.core.mode, self.core.engage_epoch, self.core.bound_session, self.last_valid)
        accepted = self.core.gate.accepted
        out = self.core.step(self.now, FollowerInbox([(c, self.now) for c in commands], list(presence)),
                             FollowerReading(measured, setpoint=self.target, mechanism_faults=self.faults))
        if self.core.gate.accepted != accepted:
            self.last_valid = self.now
        self.check(out, commands, measured, *before)
        # The device does what it was told.
        if out.device.resume:
            self.faults = ()
        if out.device.hold:
            self.target = self.measured
        if out.device.servo is not None:
            self.target = out.device.servo

    # ------------------------------------------------------------------ the invariants
    def check(self, out, commands, measured, mode_before, epoch_before, bound_before, last_valid_before) -> None:
        mode = self.core.mode
        servo = out.device.servo

        # Every mode change is exactly one Transition, chained from the mode before to the mode after.
        at = mode_before
        for event in out.events:
            self.event_seq += 1
            assert event.seq == self.event_seq, (event, self.event_seq)
            assert event.from_mode == at.value and event.to_mode != event.from_mode, (at, event)
            at = Mode(event.to_mode)
            if at in STOPPED:
                assert out.device.hold, f"entered {at.value} without telling the device to hold: {out.device}"
            if at == Mode.HOLD:
                self.check_hold_reason(event.reason, last_valid_before)
        assert at == mode, f"events {[(e.from_mode, e.to_mode) for e in out.events]} end in {at}, mode is {mode}"

        # While following, the watchdog has not expired and the bound master's token has not gone.
        if mode in FOLLOWING:
            assert self.last_valid is not None and self.now - self.last_valid <= SAFETY.watchdog_s + REL
            assert self.tokens.get(self.core.bound_session) is not False

        if servo is None:
            if mode != Mode.ENGAGED:
                self.prev_servo = None
            return
        # A servo command only while ENGAGED after the step.
        assert mode == Mode.ENGAGED, f"servo {servo} in {mode}"

        def engages(c: MasterCommand) -> bool:
            return mode_before != Mode.ENGAGED or c.session_id != bound_before or c.engage_epoch != epoch_before

        def expected(c: MasterCommand) -> Joints:  # an engage servos where the device is, then it follows
            return measured if engages(c) else LIMITS.clamp(c.setpoint - self.engage_offset)
        candidates = {_key(c): c for c in commands if c.engaged and expected(c) == servo}
        if len(candidates) > 1:
            candidates = {k: c for k, c in candidates.items()
                          if c.seq == self.core.applied_seq and c.session_id == self.core.bound_session}
        assert len(candidates) == 1, f"servo {servo} matches {list(candidates)} of {[_key(c) for c in commands]}"
        (cmd,) = candidates.values()

        # From the bound session; another only once the bound master is gone: its token went, or it has
        # been quiet for the alive grace (a token that is still there keeps a silent master bound no longer).
        if bound_before is not None and cmd.session_id != bound_before:
            token_went = self.tokens.get(bound_before) is False
            quiet = last_valid_before is None or self.now - last_valid_before >= CONFIG.alive_grace_s
            assert token_went or quiet, \
                f"{cmd.session_id} took over {self.now - last_valid_before:.3f} s after live {bound_before}'s last command"
            assert mode_before in (Mode.IDLE, Mode.HOLD), f"{cmd.session_id} took over a follower in {mode_before}"
        # Newer than everything servoed from that session, and of no older engage epoch.
        if cmd.session_id in self.applied:
            seq_max, epoch_max = self.applied[cmd.session_id]
            # within an epoch seqs only grow; a new engage epoch re-bases them (a seq far ahead cannot lock out)
            assert (cmd.engage_epoch, cmd.seq) > (epoch_max, seq_max), \
                f"servoed seq {cmd.seq} (epoch {cmd.engage_epoch}) of {cmd.session_id} after seq {seq_max} " \
                f"(epoch {epoch_max})"
            assert cmd.engage_epoch >= epoch_max, \
                f"servoed epoch {cmd.engage_epoch} of {cmd.session_id} after its epoch {epoch_max}"
        if cmd.session_id == bound_before:
            assert cmd.engage_epoch >= epoch_before, \
                f"servoed epoch {cmd.engage_epoch} of {cmd.session_id} while the core was on epoch {epoch_before}"

        # An engage servos where the device is (matched above) and its command was within max_engage_jump
        # of there; a continuation moves at most the gate's step for the command spacing (speed limit ×
        # margin × max(dt, min interval)).
        if engages(cmd):
            for s, m, j in zip(cmd.setpoint.as_tuple(), measured.as_tuple(), JUMP):
                assert abs(s - m) <= j * (1 + REL), f"engaged on {cmd.setpoint}, {measured} measured"
            self.engage_offset = cmd.setpoint - measured
        else:
            prev = self.prev_servo
            assert prev is not None, "a continuation without a previous setpoint in this ENGAGED stretch"
            dt = max(cmd.t_send - prev.t_send, SAFETY.min_rate_interval_s)
            for s, p, v in zip(servo.as_tuple(), self.prev_servo_at.as_tuple(), VMAX):
                assert abs(s - p) <= SAFETY.speed_margin * v * dt * (1 + REL), \
                    f"servo stepped {servo} from {self.prev_servo_at} in {dt:.4f} s"
        self.applied[cmd.session_id] = (cmd.seq, cmd.engage_epoch)
        self.prev_servo, self.prev_servo_at = cmd, servo

    def check_hold_reason(self, reason: str, last_valid_before: float | None) -> None:
        """HOLD for the reason that holds: the bound token gone, the watchdog run out (since the last
        valid command before this tick: one arriving after it ran out finds the follower in HOLD), a
        new feeder fault."""
        bound = self.core.bound_session
        if reason == "master_gone":
            assert self.tokens.get(bound) is False, (reason, bound, self.tokens)
        elif reason == "watchdog":
            assert last_valid_before is not None and self.now - last_valid_before > SAFETY.watchdog_s, reason
        else:
            assert reason.startswith("feeder:") and reason[len("feeder:"):] in self.faults, (reason, self.faults)

    # ------------------------------------------------------------------ the start
    @initialize(token=st.booleans(), other_token=st.sampled_from([None, True, False]))
    def engage_first(self, token, other_token):
        """m1 engages at the device's position at t=0, announced by its liveliness token (or not)."""
        m1 = self.masters["m1"]
        m1.engaged, m1.epoch = True, 1
        presence = [("m1", True)] if token else []
        if other_token is not None:
            presence.append(("m2", other_token))
        self.tick(0.0, [self.produced(m1.command(0.0))], presence)

    # ------------------------------------------------------------------ the bound master's traffic
    @rule(n=st.integers(1, 10), dt=tick_dt, moves=fractions)
    def valid(self, n, dt, moves):
        """``n`` ticks, each with the bound master's next command (or its pedal-up one)."""
        m = self.bound_master()
        for _ in range(n):
            self.tick(dt, [self.produced(m.next(self.now + dt - TRANSIT, moves))])

    @rule(dt=tick_dt, moves=fractions)
    def lost(self, dt, moves):
        m = self.bound_master()
        self.produced(m.next(self.now + dt - TRANSIT, moves))
        self.tick(dt)

    @rule(dt=tick_dt, moves=fractions)
    def held_back(self, dt, moves):
        """The link holds this one back; ``late`` delivers it."""
        m = self.bound_master()
        self.in_flight.append(self.produced(m.next(self.now + dt - TRANSIT, moves)))
        self.tick(dt)

    @precondition(lambda self: self.in_flight)
    @rule(dt=tick_dt, index=st.integers(0, 100))
    def late(self, dt, index):
        self.tick(dt, [self.in_flight.pop(index % len(self.in_flight))])

    @rule(dt=tick_dt, age=st.floats(0.0, 0.5))
    def stale(self, dt, age):
        """A fresh seq with an old send time (the link's transit jumped by ``age``)."""
        m = self.bound_master()
        self.tick(dt, [self.produced(m.command(self.now + dt - TRANSIT - age))])

    @precondition(lambda self: self.history)
    @rule(dt=tick_dt, index=st.integers(0, 10_000), how=st.sampled_from(["alone", "after_new", "twice_new"]),
          moves=fractions)
    def replayed(self, dt, index, how, moves):
        """An earlier command again (duplicate / reordered); alone, after a new one, or a new one twice."""
        old = self.history[index % len(self.history)]
        if how == "alone":
            self.tick(dt, [old])
            return
        new = self.produced(self.bound_master().next(self.now + dt - TRANSIT, moves))
        self.tick(dt, [new, old] if how == "after_new" else [new, new])

    @rule(dt=tick_dt)
    def pedal_release(self, dt):
        m = self.bound_master()
        m.engaged = False
        self.tick(dt, [self.produced(m.next(self.now + dt - TRANSIT, (0.0, 0.0, 0.0)))])

    @rule(dt=tick_dt, offset=fractions, far=st.booleans(), dof=st.integers(0, 2), how_far=st.floats(1.05, 5.0))
    def engage(self, dt, offset, far, dof, how_far):
        """The pedal goes down: a new epoch, indexed near the follower's last reported position (or far off)."""
        m = self.bound_master()
        m.engaged, m.epoch = True, m.epoch + 1
        off = [0.9 * f * j for f, j in zip(offset, JUMP)]
        if far:
            off[dof] = math.copysign(how_far * JUMP[dof], offset[dof] or 1.0)
        m.setpoint = LIMITS.clamp(Joints.of(p + o for p, o in zip(self.measured.as_tuple(), off)))
        m.t_send = self.now + dt - TRANSIT
        self.tick(dt, [self.produced(m.command(m.t_send))])

    @rule(dt=tick_dt, back=st.integers(1, 3), offset=fractions)
    def old_epoch_fresh_seq(self, dt, back, offset):
        """The bound session's id with its next seq but an older engage epoch (a confused or forged sender)."""
        m = self.bound_master()
        setpoint = LIMITS.clamp(Joints.of(p + 0.5 * f * j for p, f, j in zip(self.measured.as_tuple(), offset, JUMP)))
        self.tick(dt, [self.produced(m.command(self.now + dt - TRANSIT, setpoint=setpoint, engaged=True,
                                               epoch=max(0, self.core.engage_epoch - back)))])

    # ------------------------------------------------------------------ others
    @rule(dt=tick_dt, offset=fractions, new_epoch=st.booleans())
    def other_master(self, dt, offset, new_epoch):
        """The other master, engaged near the follower (as if indexed to its feedback)."""
        m = self.other()
        m.engaged = True
        if new_epoch or m.epoch == 0:
            m.epoch += 1
        m.setpoint = LIMITS.clamp(Joints.of(p + 0.5 * f * j for p, f, j in zip(self.measured.as_tuple(), offset, JUMP)))
        m.t_send = self.now + dt - TRANSIT
        self.tick(dt, [self.produced(m.command(m.t_send))])

    @rule(dt=tick_dt, seq=st.integers(0, 10**6), epoch=st.integers(0, 10), engaged=st.booleans(), offset=fractions)
    def intruder(self, dt, seq, epoch, engaged, offset):
        setpoint = LIMITS.clamp(Joints.of(p + 0.5 * f * j for p, f, j in zip(self.measured.as_tuple(), offset, JUMP)))
        self.tick(dt, [self.produced(MasterCommand(session_id="intruder", seq=seq, t_send=self.now + dt - TRANSIT,
                                                   setpoint=setpoint, engaged=engaged, engage_epoch=epoch))])

    @rule(dt=st.floats(0.02, 2.5))
    def time_passes(self, dt):
        """A tick after a gap (past the 100 ms watchdog, past the 1 s alive grace)."""
        self.tick(dt)

    @rule(dt=tick_dt, who=st.sampled_from(["bound", "other", "intruder"]), alive=st.booleans())
    def presence(self, dt, who, alive):
        session = {"bound": self.bound_master().session, "other": self.other().session}.get(who, who)
        self.tick(dt, presence=[(session, alive)])

    @rule(dt=tick_dt, fault=st.sampled_from(FEEDER_FAULTS))
    def feeder_fault(self, dt, fault):
        """The mechanism latches a fault (and holds itself)."""
        self.faults = (*self.faults, fault)
        self.target = self.measured
        self.tick(dt)

    @precondition(lambda self: self.ticks >= 30)
    @rule(dt=tick_dt, dice=st.integers(0, 4))
    def sensor_glitch(self, dt, dice):
        """Late in a run and now and then (1 in 5): a non-finite encoder reading (FAULT ends the run's variety)."""
        self.glitch = dice == 0
        self.tick(dt)


FollowerCoreMachine.TestCase.settings = settings(max_examples=200, stateful_step_count=50, deadline=None)
TestFollowerCoreStateful = FollowerCoreMachine.TestCase


# The shortest sequences found breaking an invariant, replayed through the same machine and checks
# (the random search above need not hit them on every run).
def test_a_fresh_seq_with_an_older_epoch_does_not_reengage():
    machine = FollowerCoreMachine()
    machine.engage_first(token=False, other_token=None)  # m1: seq 1, epoch 1
    machine.old_epoch_fresh_seq(dt=0.015625, back=1, offset=(0.0, 0.0, 0.0))  # m1: seq 2, epoch 0


def test_an_old_command_of_a_replaced_session_does_not_rebind_it():
    machine = FollowerCoreMachine()
    machine.engage_first(token=False, other_token=None)  # m1 (no liveliness token) engages
    machine.valid(n=5, dt=0.01, moves=(0.0, 0.0, 0.0))  # m1 seq 2..6 applied
    machine.time_passes(dt=1.5)  # m1 quiet for more than the alive grace: gone
    machine.other_master(dt=0.01, offset=(0.0, 0.0, 0.0), new_epoch=True)  # m2 binds
    machine.time_passes(dt=1.5)  # m2 gone the same way
    machine.replayed(dt=0.01, index=2, how="alone", moves=(0.0, 0.0, 0.0))  # m1's seq 3 again, 3 s late
