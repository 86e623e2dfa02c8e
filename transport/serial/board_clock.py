"""The boards' 32-bit microsecond clock (``board_time_us`` in every state) unwrapped to seconds, and
estimated at a host time."""

from __future__ import annotations


class BoardClock:
    """The board's 32-bit µs clock unwrapped to seconds (it wraps every 71.6 min)."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0

    def seconds(self, board_us: int) -> float:
        if self._last is not None and board_us < self._last and self._last - board_us > 1 << 31:
            self._wraps += 1
        self._last = board_us
        return (self._wraps * (1 << 32) + board_us) * 1e-6


def board_time_us(seconds: float) -> int:
    """A board clock of ``seconds`` as the 32-bit µs ``board_time_us`` it sends (the inverse of BoardClock)."""
    return int(round(seconds * 1e6)) & 0xFFFFFFFF


def elapsed_us(now_us: int, then_us: int) -> int:
    """Microseconds from board time ``then_us`` to ``now_us`` across a wrap of the 32-bit clock
    (negative when ``then_us`` is later)."""
    d = (now_us - then_us) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


class BoardTimeEstimate:
    """The board's clock as seen from the host: host arrival time minus board time of each state,
    the smallest over the last one to two ``window_s`` (the quickest way up the line; renewed, as a
    board's crystal drifts against the host's by tens of ppm). ``board_time(host_s)`` is then the
    board time of host time ``host_s``, early by that quickest way up (tens of µs on a pty)."""

    def __init__(self, window_s: float = 1.0):
        self.window_s = window_s
        self._offset: float | None = None  # this window's smallest (host - board)
        self._previous: float | None = None  # the last window's
        self._window_end: float | None = None

    def observe(self, board_s: float, host_s: float) -> None:
        offset = host_s - board_s
        if self._window_end is None or host_s >= self._window_end:
            self._previous, self._offset = self._offset, offset
            self._window_end = host_s + self.window_s
        elif offset < self._offset:
            self._offset = offset

    def board_time(self, host_s: float) -> float | None:
        """The board time at host time ``host_s``; None before the first state."""
        if self._offset is None:
            return None
        offset = self._offset if self._previous is None else min(self._offset, self._previous)
        return host_s - offset


__all__ = ["BoardClock", "BoardTimeEstimate", "board_time_us", "elapsed_us"]
