"""An explicit mode machine for the site cores: an Enum of modes, a transition table, enter and
exit hooks per mode, a reason on every transition and a typed event for each one.

Pure: the time of a transition is passed in; nothing here reads a clock.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from telecath.core.messages import Transition

M = TypeVar("M", bound=enum.Enum)


@dataclass(frozen=True)
class ModeHooks:
    """What a mode does when it is entered and left: ``hook(now, reason)``."""

    enter: Callable[[float, str], None] | None = None
    exit: Callable[[float, str], None] | None = None


class IllegalTransition(AssertionError):
    """A core asked for a transition its table does not have: a bug, never a runtime condition."""


class ModeMachine(Generic[M]):
    """The current mode, since when and why; :meth:`go` moves it along the table."""

    def __init__(self, site: str, initial: M, table: dict[M, frozenset[M]], hooks: dict[M, ModeHooks],
                 context: Callable[[], tuple[int, str]] = lambda: (0, "")):
        """table: the modes each mode may move to; context: (engage epoch, session id) for events."""
        missing = set(type(initial)) - set(table)
        if missing:
            raise ValueError(f"{site}: transition table lacks {sorted(m.value for m in missing)}")
        self.site = site
        self.mode = initial
        self.since = 0.0
        self.reason = "start"
        self._table = table
        self._hooks = hooks
        self._context = context
        self._seq = 0
        self.pending: list[Transition] = []  # events not yet handed out (see take_events)

    def go(self, now: float, new: M, reason: str) -> bool:
        """Move to ``new`` for ``reason``; False (and nothing happens) when already there."""
        if new == self.mode:
            return False
        if new not in self._table[self.mode]:
            raise IllegalTransition(f"{self.site}: no transition {self.mode.value} -> {new.value} ({reason})")
        old = self.mode
        hooks = self._hooks.get(old)
        if hooks is not None and hooks.exit is not None:
            hooks.exit(now, reason)
        self.mode, self.since, self.reason = new, now, reason
        hooks = self._hooks.get(new)
        if hooks is not None and hooks.enter is not None:
            hooks.enter(now, reason)
        self._seq += 1
        epoch, session_id = self._context()
        self.pending.append(Transition(site=self.site, seq=self._seq, t=now, from_mode=old.value, to_mode=new.value,
                                       reason=reason, engage_epoch=epoch, session_id=session_id))
        return True

    def allowed(self, new: M) -> bool:
        return new in self._table[self.mode]

    def take_events(self) -> list[Transition]:
        """The transitions since the last call, oldest first."""
        events, self.pending = self.pending, []
        return events

    @property
    def transitions(self) -> int:
        return self._seq
