"""The follower's command gate: which master commands it may act on (pure: times are passed in).

A master setpoint is applied only if it is finite, of this protocol version, from the
bound master session, newer than the last one, fresh, within joint and speed limits,
and (when engaging) close to where the follower already is. Anything else is dropped
and counted by reason. The modes these verdicts move between live in
:mod:`follower_site.core`; the gate reports when its watchdog has expired.

An engage starts where the follower stands: when the engaging command's setpoint is elsewhere (the
first commands of the engage were lost while the hand moved on), the difference becomes the engage
offset, taken off every setpoint of the epoch until the master's commands say they are re-indexed for
this engage (``MasterCommand.engage_seq``); the setpoint never steps (docs/protocol.md).
"""

from __future__ import annotations

import enum
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from telecath.core.joints import MAX_ENGAGE_JUMP, JointLimits, Joints
from telecath.core.messages import PROTOCOL_VERSION, MasterCommand, Mode

DROP_REASONS = (
    "version",          # another protocol version
    "not_finite",       # NaN or inf in setpoint, velocity, t_send or the coupling packet
    "wrong_session",    # not the bound master session (while that master is alive)
    "stale_seq",        # sequence number not newer than the last accepted (replay, duplicate, reordered)
    "stale",            # older than max_age relative to the freshest command seen
    "future",           # fresher than max_age beyond the freshest ever seen: a send time from the future
    "out_of_range",     # setpoint outside the joint limits
    "over_speed",       # velocity field or implied setpoint rate above the speed limit
    "jump",             # engaging would jump more than max_engage_jump from the current position
    "needs_reengage",   # follower is in HOLD: only a new engage epoch may leave it
    "old_epoch",        # from the bound master but an engage epoch older than the current one
    "retired_session",  # from a master session that was bound before and replaced: never again
    "other_follower",   # an engage indexed against another follower process (this one restarted since)
    "not_engaged",      # no master bound and the command does not engage
    "fault",            # the follower is in FAULT: nothing is acted on until it restarts
)


@dataclass(frozen=True)
class SafetyConfig:
    """Safety limits. Times in s; ``max_engage_jump`` per DOF in interface units."""

    limits: JointLimits = JointLimits()
    watchdog_s: float = 0.100
    max_age_s: float = 0.100
    max_engage_jump: Joints = MAX_ENGAGE_JUMP
    speed_margin: float = 1.5  # implied setpoint rate may exceed max_speed by this factor (timing noise)
    min_rate_interval_s: float = 0.002  # below this t_send spacing, implied rates are not checked


class Verdict(enum.Enum):
    """What an accepted command asks of the follower core (a dropped one yields its reason instead)."""

    ENGAGE = "engage"  # a new engage (epoch, session, or from IDLE/CLUTCH): index here and apply
    APPLY = "apply"  # servo this setpoint
    RELEASE = "release"  # the pedal is up: stop following (ENGAGED -> CLUTCH)


class _WindowMin:
    """Minimum of values seen over the last ``buckets`` × ``bucket_s`` seconds."""

    def __init__(self, bucket_s: float = 1.0, buckets: int = 10):
        self._bucket_s = bucket_s
        self._mins: deque[tuple[int, float]] = deque(maxlen=buckets)

    def add(self, t: float, value: float) -> float:
        index = int(t // self._bucket_s)
        if self._mins and self._mins[-1][0] == index:
            if value < self._mins[-1][1]:
                self._mins[-1] = (index, value)
        else:
            self._mins.append((index, value))
        while self._mins and self._mins[0][0] <= index - self._mins.maxlen:
            self._mins.popleft()
        return min(v for _, v in self._mins)

    def current(self) -> float | None:
        """The minimum so far (None before the first value)."""
        return min(v for _, v in self._mins) if self._mins else None


RETIRED_KEPT = 64  # replaced master sessions remembered (a replay of an older one is a new session)


class CommandGate:
    """The follower's acceptance rules for master commands (pure; times are passed in).

    It remembers what the rules need (the bound master, its last seq, epoch and setpoint, the
    transit reference) and counts drops by reason; the follower core owns the mode and passes it in.
    """

    def __init__(self, config: SafetyConfig, follower_id: str = ""):
        self.config = config
        self.follower_id = follower_id
        self.bound_session: str | None = None
        self.engage_epoch = 0
        self.last_seq = 0
        self.last_valid_at: float | None = None
        self.last_setpoint: Joints | None = None  # the last applied setpoint, in the follower's frame
        self.engage_seq = 0  # seq of the command the current engage was accepted on
        self.engage_offset: Joints | None = None  # taken off setpoints until the master re-indexes (None: none)
        self._last_setpoint_t_send: float | None = None
        self.drops: Counter[str] = Counter()
        self.accepted = 0
        self._transit_min = _WindowMin()
        self._retired: deque[str] = deque(maxlen=RETIRED_KEPT)  # sessions once bound, then replaced

    def drop(self, reason: str) -> str:
        self.drops[reason] += 1
        return reason

    def check(self, cmd: MasterCommand, t_recv: float, measured: Joints, mode: Mode,
              master_alive: Callable[[str], bool]) -> Verdict | str:
        """A :class:`Verdict` for an accepted command (the gate's memory moves on), else the drop reason."""
        if cmd.version != PROTOCOL_VERSION:
            return self.drop("version")
        if not (cmd.setpoint.is_finite() and cmd.velocity.is_finite() and math.isfinite(cmd.t_send)
                and (cmd.coupling is None or cmd.coupling.is_finite())):
            return self.drop("not_finite")
        new_session = cmd.session_id != self.bound_session
        rebase = new_session or (cmd.engaged and cmd.engage_epoch > self.engage_epoch)
        reason = (self._binding(cmd, mode, master_alive) if new_session
                  else self._sequence(cmd, t_recv, rebase))
        if reason is None:
            reason = self._motion(cmd, measured, mode, new_session)
        if isinstance(reason, str):
            return self.drop(reason)
        return self._accept(cmd, t_recv, rebase, reason, measured)

    def follower_setpoint(self, cmd: MasterCommand) -> Joints:
        """The command's setpoint in the follower's frame: less the engage offset, unless the command
        is re-indexed for this engage; kept in the joint limits (it stops at an edge, as the master's
        setpoints do: one within range as sent is never dropped for the follower's own shift)."""
        if self.engage_offset is None or cmd.engage_seq == self.engage_seq:
            return cmd.setpoint
        return self.config.limits.clamp(cmd.setpoint - self.engage_offset)

    def _binding(self, cmd: MasterCommand, mode: Mode, master_alive: Callable[[str], bool]) -> str | None:
        """Why a command of a session other than the bound one may not bind it (None: it may)."""
        if self.bound_session is not None and (mode in (Mode.ENGAGED, Mode.CLUTCH) or master_alive(self.bound_session)):
            return "wrong_session"
        if cmd.session_id in self._retired:
            return "retired_session"
        return None if cmd.engaged else "not_engaged"

    def _sequence(self, cmd: MasterCommand, t_recv: float, rebase: bool) -> str | None:
        """Order and freshness within the bound session; a new engage epoch re-bases both, so a
        sequence number or send time far ahead cannot lock the master out for good."""
        if rebase:
            return None
        if cmd.seq <= self.last_seq:
            return "stale_seq"
        if cmd.engage_epoch < self.engage_epoch:
            return "old_epoch"
        transit, reference = t_recv - cmd.t_send, self._transit_min.current()
        if reference is not None and transit < reference - self.config.max_age_s:
            return "future"  # a send time can only make a command older, never fresher: not a reference
        if transit - self._transit_min.add(t_recv, transit) > self.config.max_age_s:
            return "stale"
        return None

    def _motion(self, cmd: MasterCommand, measured: Joints, mode: Mode, new_session: bool) -> bool | str:
        """Range, speed, engage rules: whether the command engages, or why it is dropped."""
        cfg = self.config
        engaging = cmd.engaged and (new_session or cmd.engage_epoch != self.engage_epoch
                                    or mode in (Mode.IDLE, Mode.CLUTCH))
        if cfg.limits.position_violation(cmd.setpoint) is not None:
            return "out_of_range"
        if cfg.limits.speed_violation(cmd.velocity) is not None:
            return "over_speed"
        if mode == Mode.HOLD and cmd.engaged and not new_session and cmd.engage_epoch <= self.engage_epoch:
            return "needs_reengage"
        if engaging:
            if cmd.follower_id != self.follower_id:
                return "other_follower"
            if _exceeds(cmd.setpoint - measured, cfg.max_engage_jump):
                return "jump"
        elif cmd.engaged and self._implied_over_speed(self.follower_setpoint(cmd), cmd.t_send):
            return "over_speed"
        return engaging

    def _accept(self, cmd: MasterCommand, t_recv: float, rebase: bool, engaging: bool, measured: Joints) -> Verdict:
        if cmd.session_id != self.bound_session:
            if self.bound_session is not None:
                self._retired.append(self.bound_session)
            self.bound_session = cmd.session_id
        if rebase:
            self._transit_min = _WindowMin()
            self._transit_min.add(t_recv, t_recv - cmd.t_send)
        self.accepted += 1
        self.last_seq = cmd.seq
        self.last_valid_at = t_recv
        if engaging:
            self._start_engage(cmd, measured)
            setpoint = cmd.setpoint if self.engage_offset is None else measured
        else:
            setpoint = self.follower_setpoint(cmd)
            if cmd.engage_seq == self.engage_seq:
                self.engage_offset = None  # the master re-indexed for this engage: its setpoints are ours now
        if not cmd.engaged:
            return Verdict.RELEASE
        self.last_setpoint = setpoint
        self._last_setpoint_t_send = cmd.t_send
        return Verdict.ENGAGE if engaging else Verdict.APPLY

    def _start_engage(self, cmd: MasterCommand, measured: Joints) -> None:
        """Engage where the follower stands (``measured``: its engage reference). A setpoint elsewhere
        (within max_engage_jump: the engage's first commands were lost while the hand moved on) is taken
        off the epoch's setpoints until the master re-indexes. A closed-loop command's tip target cannot
        be shifted in joints: it engages on its setpoint, as the gate allowed."""
        self.engage_epoch, self.engage_seq = cmd.engage_epoch, cmd.seq
        offset = cmd.setpoint - measured
        self.engage_offset = None if cmd.control == "closed" or offset == Joints.ZERO else offset

    def _implied_over_speed(self, setpoint: Joints, t_send: float) -> bool:
        """The step from the last applied setpoint over the sender's interval between them (an interval
        longer than the receiver's plus ``max_age_s`` was already dropped as ``future``)."""
        if self.last_setpoint is None or self._last_setpoint_t_send is None:
            return False
        dt = t_send - self._last_setpoint_t_send
        if dt < self.config.min_rate_interval_s:
            dt = self.config.min_rate_interval_s
        delta = setpoint - self.last_setpoint
        allowed = self.config.limits.max_speed
        m = self.config.speed_margin
        return any(abs(d) / dt > m * vmax for d, vmax in zip(delta.as_tuple(), allowed.as_tuple()))

    def watchdog_expired(self, now: float) -> bool:
        """No valid command for longer than ``watchdog_s`` (False before the first one)."""
        return self.last_valid_at is not None and now - self.last_valid_at > self.config.watchdog_s


def _exceeds(delta: Joints, tolerance: Joints) -> bool:
    return any(abs(d) > tol for d, tol in zip(delta.as_tuple(), tolerance.as_tuple()))


__all__ = ["CommandGate", "SafetyConfig", "Verdict", "DROP_REASONS"]
