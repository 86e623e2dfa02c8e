"""The follower's command gate: which master commands it may act on (pure: times are passed in).

A master setpoint is applied only if it is finite, of this protocol version, from the
bound master session, newer than the last one, fresh, within joint and speed limits,
and (when engaging) close to where the follower already is. Anything else is dropped
and counted by reason. The modes these verdicts move between live in
:mod:`follower_site.core`; the gate reports when its watchdog has expired.
"""

from __future__ import annotations

import enum
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from telecath.core.joints import JointLimits, Joints
from telecath.core.messages import PROTOCOL_VERSION, MasterCommand, Mode

DROP_REASONS = (
    "version",          # another protocol version
    "not_finite",       # NaN or inf in setpoint or velocity
    "wrong_session",    # not the bound master session (while that master is alive)
    "stale_seq",        # sequence number not newer than the last accepted (replay, duplicate, reordered)
    "stale",            # older than max_age relative to the freshest command seen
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
    max_engage_jump: Joints = Joints(1.0, 2.0, 2.0)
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
        self.last_setpoint: Joints | None = None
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
        cfg = self.config
        if cmd.version != PROTOCOL_VERSION:
            return self.drop("version")
        if not (cmd.setpoint.is_finite() and cmd.velocity.is_finite()) or cmd.t_send != cmd.t_send:
            return self.drop("not_finite")
        new_session = cmd.session_id != self.bound_session
        if new_session:
            if self.bound_session is not None and (mode in (Mode.ENGAGED, Mode.CLUTCH)
                                                   or master_alive(self.bound_session)):
                return self.drop("wrong_session")
            if cmd.session_id in self._retired:
                return self.drop("retired_session")
            if not cmd.engaged:
                return self.drop("not_engaged")
        elif cmd.seq <= self.last_seq:
            return self.drop("stale_seq")
        elif cmd.engage_epoch < self.engage_epoch:
            return self.drop("old_epoch")
        if not new_session:
            transit_min = self._transit_min.add(t_recv, t_recv - cmd.t_send)
            if (t_recv - cmd.t_send) - transit_min > cfg.max_age_s:
                return self.drop("stale")
        if cfg.limits.position_violation(cmd.setpoint) is not None:
            return self.drop("out_of_range")
        if cfg.limits.speed_violation(cmd.velocity) is not None:
            return self.drop("over_speed")
        engaging = cmd.engaged and (new_session or cmd.engage_epoch != self.engage_epoch
                                    or mode in (Mode.IDLE, Mode.CLUTCH))
        if mode == Mode.HOLD and cmd.engaged and not new_session and cmd.engage_epoch <= self.engage_epoch:
            return self.drop("needs_reengage")
        if engaging:
            if cmd.follower_id != self.follower_id:
                return self.drop("other_follower")
            if _exceeds(cmd.setpoint - measured, cfg.max_engage_jump):
                return self.drop("jump")
        elif cmd.engaged and self._implied_over_speed(cmd):
            return self.drop("over_speed")
        return self._accept(cmd, t_recv, new_session, engaging)

    def _accept(self, cmd: MasterCommand, t_recv: float, new_session: bool, engaging: bool) -> Verdict:
        if new_session:
            if self.bound_session is not None:
                self._retired.append(self.bound_session)
            self.bound_session = cmd.session_id
            self._transit_min = _WindowMin()
            self._transit_min.add(t_recv, t_recv - cmd.t_send)
        self.accepted += 1
        self.last_seq = cmd.seq
        self.last_valid_at = t_recv
        if not cmd.engaged:
            return Verdict.RELEASE
        if engaging:
            self.engage_epoch = cmd.engage_epoch
        self.last_setpoint = cmd.setpoint
        self._last_setpoint_t_send = cmd.t_send
        return Verdict.ENGAGE if engaging else Verdict.APPLY

    def _implied_over_speed(self, cmd: MasterCommand) -> bool:
        if self.last_setpoint is None or self._last_setpoint_t_send is None:
            return False
        dt = cmd.t_send - self._last_setpoint_t_send
        if dt < self.config.min_rate_interval_s:
            dt = self.config.min_rate_interval_s
        delta = cmd.setpoint - self.last_setpoint
        allowed = self.config.limits.max_speed
        m = self.config.speed_margin
        return any(abs(d) / dt > m * vmax for d, vmax in zip(delta.as_tuple(), allowed.as_tuple()))

    def watchdog_expired(self, now: float) -> bool:
        """No valid command for longer than ``watchdog_s`` (False before the first one)."""
        return self.last_valid_at is not None and now - self.last_valid_at > self.config.watchdog_s


def _exceeds(delta: Joints, tolerance: Joints) -> bool:
    return any(abs(d) > tol for d, tol in zip(delta.as_tuple(), tolerance.as_tuple()))


__all__ = ["CommandGate", "SafetyConfig", "Verdict", "DROP_REASONS"]
